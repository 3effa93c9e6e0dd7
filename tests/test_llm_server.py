"""The LLM planner against a real OpenAI-compatible server: llama-cpp-python's, on loopback,
serving a tiny GGUF that the test writes (tests/tiny_gguf.py: the protocol, the chat template,
the grammar-constrained decoding and the token counts are real; the model's content is not).

Each case drives the service's own code (the planner, the planning loop, the HTTP service) with
default settings besides the URL and the model. "Every call sent is recorded" is checked against
the server's own access log: the requests it answered equal the attempts the calls recorded.

The suite's fakes (tests/openai_stub.py) stay for hostile and edge cases.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from llama_server import LlamaServer, llama_server_available, run_llama_server
from server_fixture import run_server, server_settings_for, wait_episode
from tiny_gguf import write_tiny_gguf

from hybrid_agent.agent import HybridAgent
from hybrid_agent.commands.planner import probe_inputs
from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import Cadence, EpisodeRecord, PlannerCall
from hybrid_agent.envs import make_env
from hybrid_agent.executor.checkpoint import load_executor
from hybrid_agent.planner import LLMPlanner
from hybrid_agent.planner.checks import (
    analysis_problems,
    curriculum_problems,
    reward_problems,
    strategy_problems,
)
from hybrid_agent.planner.probe import probe
from hybrid_agent.store.models_registry import SHIPPED_MODELS_DIR

REASON = llama_server_available()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

N_CTX = 32768  # a byte-level vocabulary: a schema in the prompt alone is ~10k tokens
ANSWERED = ("ok", "repaired")


@pytest.fixture(scope="module")
def llama(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LlamaServer]:
    directory = tmp_path_factory.mktemp("llama")
    model = write_tiny_gguf(directory / "tiny.gguf", n_ctx=N_CTX)
    with run_llama_server(model, n_ctx=N_CTX, log_dir=directory) as server:
        yield server


def settings_for(server: LlamaServer, **overrides: Any) -> PlannerSettings:
    """The defaults, but for the endpoint: what a user sets."""
    return PlannerSettings(kind="llm", base_url=server.base_url, model=server.model, **overrides)


def llm_calls(calls: list[dict[str, Any]] | list[PlannerCall]) -> list[Any]:
    return [c for c in calls if (c["backend"] if isinstance(c, dict) else c.backend) == "llm"]


def attempts(calls: list[Any]) -> int:
    return sum(c["attempts"] if isinstance(c, dict) else c.attempts for c in calls)


def outcome(call: Any) -> str:
    return str(call["outcome"] if isinstance(call, dict) else call.outcome)


# --------------------------------------------------------------------------- the planner


def test_every_answer_kind_is_answered_validated_and_counted(llama: LlamaServer) -> None:
    planner = LLMPlanner(settings=settings_for(llama))
    inputs = probe_inputs()
    ctx, task, digest = inputs.ctx, inputs.task, inputs.digest
    before = llama.completions_served()
    try:
        strategy = planner.strategy(ctx)
        reward = planner.reward_shaping(task)
        curriculum = planner.curriculum(task)
        analysis = planner.analyze(digest)
    finally:
        planner.close()
    calls = [strategy.call, reward.call, curriculum.call, analysis.call]
    assert [outcome(c) in ANSWERED for c in calls] == [True] * 4, calls
    # the server took json_object with the schema; json_schema was refused once (a 500)
    assert planner.endpoint.dialect == "json_object_schema"
    assert strategy.call.attempts >= 2 and attempts(calls[1:]) == 3
    for call in calls:  # tokens as the server reported them
        assert call.prompt_tokens and call.prompt_tokens > 100 and call.completion_tokens
    assert analysis.call.prompt_tokens > strategy.call.prompt_tokens  # type: ignore[operator]
    # validated and bounded: the same checks as any answer
    assert strategy_problems(strategy.value, ctx) == []
    assert reward_problems(reward.value, task) == []
    assert curriculum_problems(curriculum.value, task) == []
    assert analysis_problems(analysis.value, digest) == []
    assert all(stage.budget_steps >= 100 for stage in curriculum.value.stages)  # clamped up
    assert llama.completions_served() - before == attempts(calls)


def test_a_prompt_longer_than_the_context_is_trimmed_to_fit(tmp_path: Path) -> None:
    model = write_tiny_gguf(tmp_path / "tiny.gguf", n_ctx=4096)
    ctx = probe_inputs().ctx
    long = ctx.model_copy(update={"recent_rewards": [float(i % 7) for i in range(256)]})
    with run_llama_server(model, n_ctx=4096, log_dir=tmp_path) as small:
        planner = LLMPlanner(settings=settings_for(small, dialect="json_object_schema"))
        try:
            planned = planner.strategy(long)
        finally:
            planner.close()
        log = small.log_tail(100_000)
    assert outcome(planned.call) in ANSWERED, planned.call
    assert planned.call.attempts == 2  # one context-length error, then the trimmed prompt
    assert planner.endpoint.n_ctx == 4096  # as the error said
    assert re.search(r'"POST /v1/chat/completions HTTP/1.1" 400', log)


def test_planner_check_reports_the_working_dialect(llama: LlamaServer) -> None:
    report = probe(settings_for(llama), probe_inputs())
    assert report.reachable and report.model_listed and report.problem is None
    accepted = {d.dialect: d.accepted for d in report.dialects}
    assert accepted == {
        "json_schema": False,  # its 500 names response_format: a rejection, not a crash
        "json_object_schema": True,
        "json_object": True,
        "prompt": True,
    }
    assert report.dialect == "json_object_schema"
    assert [outcome(c) in ANSWERED for c in report.calls] == [True] * 4
    settings = report.settings()
    assert settings["HYBRID_AGENT_PLANNER__DIALECT"] == "json_object_schema"
    assert report.n_ctx is None  # llama-cpp-python states its context only in errors


# --------------------------------------------------------------------------- episodes


def test_cartpole_and_pinball_episodes_over_http_are_answered_by_the_llm(
    llama: LlamaServer, tmp_path: Path
) -> None:
    settings = server_settings_for(tmp_path, planner=settings_for(llama))
    before = llama.completions_served()
    with run_server(settings) as live:
        c = live.client
        episodes = []
        for spec in (
            {"env_id": "CartPole-v1", "seed": 3},
            {"env_id": "ALE/VideoPinball-v5", "seed": 1, "max_steps": 600},
        ):
            body = {**spec, "planner": {"kind": "llm", "mode": "sync"}}
            r = c.post("/v1/episodes", json=body)
            assert r.status_code == 202, r.text
            episode = wait_episode(c, r.json()["id"], timeout_s=600)
            assert episode["status"] == "succeeded", episode
            episodes.append(episode)
        calls = [c.get(e["links"]["planner_calls"]).json()["items"] for e in episodes]
        analysis = c.post(
            "/v1/analyses",
            json={"episode_ids": [e["id"] for e in episodes[1:]], "planner": {"kind": "llm"}},
        )
        metrics = c.get("/metrics").text
    for made in calls:
        answered = [k for k in llm_calls(made) if outcome(k) in ANSWERED]
        assert len(made) >= 2 and len(answered) >= 0.9 * len(made), made
    assert analysis.status_code == 201, analysis.text
    call = analysis.json()["planner_call"]
    assert call["backend"] == "llm" and outcome(call) in ANSWERED, call
    # every request the server answered belongs to a recorded call
    sent = attempts(llm_calls(calls[0])) + attempts(llm_calls(calls[1])) + call["attempts"]
    assert llama.completions_served() - before == sent
    counted = sum(
        float(m.group(1))
        for m in re.finditer(r'planner_calls_total\{backend="llm"[^}]*\} ([0-9.]+)', metrics)
    )
    assert counted == len(llm_calls(calls[0])) + len(llm_calls(calls[1])) + 1


def cartpole_agent(planner: LLMPlanner, mode: str, **cadence: Any) -> HybridAgent:
    executor, _ = load_executor(SHIPPED_MODELS_DIR / "cartpole-dqn", seed=0)
    return HybridAgent(
        executor=executor,
        env_id="CartPole-v1",
        planner=planner,
        cadence=Cadence(mode=mode, **cadence),  # type: ignore[arg-type]
    )


def play_cartpole(agent: HybridAgent, planner: LLMPlanner) -> EpisodeRecord:
    """One CartPole episode (seed 0); the planner is closed afterwards, as the service does."""
    env = make_env("CartPole-v1", seed=0)
    try:
        return agent.run_episode(env, seed=0)
    finally:
        env.close()
        planner.close()


def test_an_async_cartpole_episode_records_every_call_it_sent(llama: LlamaServer) -> None:
    planner = LLMPlanner(settings=settings_for(llama))
    agent = cartpole_agent(planner, "async", every_n=20)
    before = llama.completions_served()
    record = play_cartpole(agent, planner)
    assert record.length == 500  # the shipped model balances the pole to the time limit
    sent = llama.completions_served() - before
    assert sent >= 1
    # the call still running at the end was waited for: recorded, with the requests it made
    assert attempts(llm_calls(record.planner_calls)) == sent
    assert all(outcome(c) != "abandoned" for c in record.planner_calls)


def test_a_server_killed_mid_episode_falls_back_cleanly(tmp_path: Path) -> None:
    model = write_tiny_gguf(tmp_path / "tiny.gguf", n_ctx=N_CTX)
    with run_llama_server(model, n_ctx=N_CTX, log_dir=tmp_path) as doomed:
        planner = LLMPlanner(settings=settings_for(doomed, dialect="json_object_schema"))
        answered: list[PlannerCall] = []

        def kill_after_the_first_answer(call: PlannerCall) -> None:
            if call.backend == "llm" and call.outcome in ANSWERED and not answered:
                answered.append(call)
                doomed.kill()  # sync mode: between two steps of the episode, every time

        agent = cartpole_agent(planner, "sync", every_n=50)
        agent.on_call = kill_after_the_first_answer
        record = play_cartpole(agent, planner)
    calls = record.planner_calls
    assert record.length == 500 and len(calls) == 10  # every 50 steps, none lost
    assert outcome(calls[0]) in ANSWERED
    for call in calls[1:]:
        assert call.outcome == "fallback", call
        assert (call.fallback_reason or "").startswith("unreachable: ConnectError"), call
