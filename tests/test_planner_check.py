"""``hybrid-agent planner check`` against fakes that each speak one structured-output dialect
(tests/openai_stub.py ``dialect_server``; the real llama-cpp-python server is in
tests/test_llm_server.py)."""

from __future__ import annotations

import json

import pytest
from openai_stub import (  # noqa: F401  (openai_stub_fixture registers the `openai_stub` fixture)
    OpenAIStub,
    dialect_server,
    error_reply,
    openai_stub_fixture,
)

from hybrid_agent.cli import main
from hybrid_agent.planner.dialects import DIALECTS


def check(stub: OpenAIStub, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    code = main(["planner", "check", "--base-url", stub.base_url, "--model", "stub-model", *extra])
    return code, capsys.readouterr().out


@pytest.mark.parametrize("dialect", DIALECTS)
def test_check_reports_the_dialect_a_server_speaks(
    openai_stub: OpenAIStub, capsys: pytest.CaptureFixture[str], dialect: str
) -> None:
    openai_stub.default = dialect_server(dialect)
    code, out = check(openai_stub, capsys, "--json")
    report = json.loads(out)
    assert code == 0 and report["dialect"] == dialect
    assert report["reachable"] and report["model_listed"]
    first = next(d["dialect"] for d in report["dialects"] if d["accepted"])
    assert first == dialect
    calls = report["calls"]
    assert [c["capability"] for c in calls] == [
        "strategy",
        "reward_shaping",
        "curriculum",
        "analyze",
    ]
    assert all(c["outcome"] == "ok" and c["prompt_tokens"] for c in calls), calls
    settings = report["settings"]
    assert settings["HYBRID_AGENT_PLANNER__BASE_URL"] == openai_stub.base_url
    # pinned where auto would first pay for the rejected forms
    assert settings.get("HYBRID_AGENT_PLANNER__DIALECT") == (
        None if dialect == "json_schema" else dialect
    )


def test_check_prints_a_table_and_the_settings(
    openai_stub: OpenAIStub, capsys: pytest.CaptureFixture[str]
) -> None:
    openai_stub.default = dialect_server("json_object_schema")
    openai_stub.props = {"default_generation_settings": {"n_ctx": 4096}}  # as llama-server says
    code, out = check(openai_stub, capsys)
    assert code == 0
    assert "context    4096 (GET /props)" in out
    assert "json_schema          no" in out and "json_object_schema   yes" in out
    assert "HYBRID_AGENT_PLANNER__DIALECT=json_object_schema" in out
    assert "HYBRID_AGENT_PLANNER__CONTEXT_TOKENS=4096" in out


def test_check_says_when_the_model_is_not_listed_and_nothing_works(
    openai_stub: OpenAIStub, capsys: pytest.CaptureFixture[str]
) -> None:
    openai_stub.models = ["llama3.2"]
    openai_stub.default = error_reply(404, "model 'stub-model' not found")
    code, out = check(openai_stub, capsys)
    assert code == 1
    assert "listed     no (listed: llama3.2)" in out
    assert "problem: no structured-output dialect was accepted" in out


def test_check_of_an_unreachable_endpoint_fails_saying_so(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(["planner", "check", "--base-url", "http://127.0.0.1:9/v1", "--model", "m"])
    out = capsys.readouterr().out
    assert code == 1 and "reachable  no" in out and "problem: unreachable: ConnectError" in out
