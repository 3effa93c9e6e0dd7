"""Structured-output dialects, error replies read by their meaning, and prompts fitted to a
server's context (hybrid_agent/planner/dialects.py), against the scripted server.

The error texts are the ones real servers send (llama-cpp-python 0.3.36 was seen sending the
first; the others are as OpenAI, vLLM and llama.cpp's llama-server word them).
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from openai_stub import (  # noqa: F401  (openai_stub_fixture registers the `openai_stub` fixture)
    OpenAIStub,
    chat_reply,
    error_reply,
    openai_stub_fixture,
)

from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import EpisodeDigest, PlanningContext, Strategy
from hybrid_agent.planner import LLMPlanner, RulesPlanner
from hybrid_agent.planner.dialects import DIALECTS, read_error
from hybrid_agent.planner.narrow import narrow_to_context
from hybrid_agent.planner.prompts import HISTORY, analysis_messages, fit, size, strategy_messages
from hybrid_agent.planner.wire import to_wire, wire_schema

CTX = PlanningContext(
    env_id="CartPole-v1",
    event="periodic",
    step=100,
    features={"cart_x": 0.1, "pole_angle": -0.02},
    action_names=["LEFT", "RIGHT"],
    recent_rewards=[1.0] * 64,
)
GOOD = Strategy(action_bias={"LEFT": 0.2}, horizon=50, rationale="lean left")
SENT_SCHEMA = narrow_to_context(wire_schema(Strategy), CTX)

# llama-cpp-python 0.3.36 on response_format json_schema (a 500, from its pydantic model)
LLAMA_CPP_PYTHON_REJECTS = (
    "1 validation error for CreateChatCompletionRequest\nresponse_format.type\n"
    "  Input should be 'text' or 'json_object' [type=literal_error, input_value='json_schema']"
)
OPENAI_CONTEXT = (
    "This model's maximum context length is 2048 tokens. However, you requested 2600 tokens "
    "(1576 in the messages, 1024 in the completion). Please reduce the length of the messages."
)
LLAMA_SERVER_CONTEXT = json.dumps(
    {
        "error": {
            "code": 400,
            "message": "the request exceeds the available context size, try increasing it",
            "type": "exceed_context_size_error",
            "n_prompt_tokens": 9000,
            "n_ctx": 8192,
        }
    }
)


def make(stub: OpenAIStub, **overrides: Any) -> LLMPlanner:
    settings = {
        "kind": "llm",
        "base_url": stub.base_url,
        "model": "stub-model",
        "timeout_s": 5.0,
        "max_retries": 1,
        "max_retry_wait_s": 0.5,
        **overrides,
    }
    return LLMPlanner(settings=PlannerSettings.model_validate(settings))


# --------------------------------------------------------------------------- reading errors


@pytest.mark.parametrize(
    ("status", "text", "kind"),
    [
        (500, LLAMA_CPP_PYTHON_REJECTS, "dialect"),
        (400, "response_format json_schema is not supported", "dialect"),
        (422, "Invalid schema for response_format 'Strategy': ...", "dialect"),
        (400, OPENAI_CONTEXT, "context"),
        (400, "Requested tokens (7700) exceed context window of 2048", "context"),
        (400, "maximum context length is 2048 tokens", "context"),  # even when naming a schema
        (400, "bad request", "other"),
        (500, "CUDA out of memory", "other"),  # a crash to retry, not a rejection
        (401, "invalid api key: response_format not allowed", "other"),  # auth first
    ],
)
def test_errors_are_read_by_their_meaning(status: int, text: str, kind: str) -> None:
    assert read_error(status, text).kind == kind


def test_context_errors_give_the_context_and_prompt_size() -> None:
    openai = read_error(400, OPENAI_CONTEXT)
    assert (openai.n_ctx, openai.prompt_tokens) == (2048, 1576)
    raw = read_error(400, "Requested tokens (7700) exceed context window of 2048")
    assert (raw.n_ctx, raw.prompt_tokens) == (2048, 7700)


# --------------------------------------------------------------------------- dialects in turn


def test_each_dialect_in_turn_until_one_works(openai_stub: OpenAIStub) -> None:
    openai_stub.script(
        error_reply(500, LLAMA_CPP_PYTHON_REJECTS),
        error_reply(422, "response_format.schema: extra fields not permitted"),
        error_reply(400, "response_format type json_object is not supported"),
        chat_reply(GOOD.model_dump(mode="json")),  # a prompt-only answer in the model's shape
    )
    planner = make(openai_stub)
    planned = planner.strategy(CTX)
    assert planned.value == GOOD and planned.call.outcome == "ok"
    assert planned.call.attempts == 4
    formats = [r.response_format for r in openai_stub.requests]
    assert formats[0] is not None and formats[0]["type"] == "json_schema"
    assert formats[0]["json_schema"]["schema"] == SENT_SCHEMA
    assert formats[1:] == [
        {"type": "json_object", "schema": SENT_SCHEMA},
        {"type": "json_object"},
        None,
    ]
    schema_text = json.dumps(SENT_SCHEMA, separators=(",", ":"))
    # the schema is in the prompt only where the server does not enforce it
    in_prompt = [schema_text in r.messages[0]["content"] for r in openai_stub.requests]
    assert in_prompt == [False, False, True, True]
    assert planner.endpoint.dialect == "prompt"


def test_what_worked_is_remembered_per_endpoint(openai_stub: OpenAIStub) -> None:
    openai_stub.script(
        error_reply(500, LLAMA_CPP_PYTHON_REJECTS),
        chat_reply(to_wire(GOOD)),
        chat_reply(to_wire(GOOD)),
    )
    assert make(openai_stub).strategy(CTX).call.attempts == 2
    # a second planner of the same endpoint (the next episode) starts where the first ended
    again = make(openai_stub).strategy(CTX)
    assert again.call.attempts == 1 and again.value == GOOD
    assert openai_stub.requests[2].response_format == {"type": "json_object", "schema": SENT_SCHEMA}
    # another model on the same server knows nothing yet
    assert make(openai_stub, model="other").endpoint.dialect is None


def test_a_pinned_dialect_is_the_only_one_tried(openai_stub: OpenAIStub) -> None:
    openai_stub.script(error_reply(400, "response_format json_object is not supported"))
    planned = make(openai_stub, dialect="json_object").strategy(CTX)
    assert (
        planned.call.outcome == "fallback" and planned.value == RulesPlanner().strategy(CTX).value
    )
    assert (planned.call.fallback_reason or "").startswith("dialect: json_object rejected (400)")
    assert [r.response_format for r in openai_stub.requests] == [{"type": "json_object"}]


def test_a_400_that_is_not_about_the_format_falls_back_at_once(openai_stub: OpenAIStub) -> None:
    openai_stub.script(error_reply(400, "bad request"))
    planner = make(openai_stub)
    planned = planner.strategy(CTX)
    assert (planned.call.fallback_reason or "").startswith("http_400: bad request")
    assert len(openai_stub.requests) == 1 and planner.endpoint.dialect is None


def test_a_plain_500_is_retried_in_the_same_dialect(openai_stub: OpenAIStub) -> None:
    openai_stub.script(error_reply(500, "CUDA out of memory"), chat_reply(to_wire(GOOD)))
    planner = make(openai_stub)
    assert planner.strategy(CTX).call.attempts == 2
    first, second = openai_stub.requests
    assert first.response_format == second.response_format
    assert planner.endpoint.dialect == "json_schema"


def test_every_dialect_rejected_falls_back_with_the_last_reason(openai_stub: OpenAIStub) -> None:
    for _ in DIALECTS:
        openai_stub.script(error_reply(400, "structured output is not supported"))
    planned = make(openai_stub).strategy(CTX)
    assert (planned.call.fallback_reason or "").startswith("dialect: prompt rejected (400)")
    assert len(openai_stub.requests) == len(DIALECTS)


# --------------------------------------------------------------------------- fitting the context


def long_digest(n: int = 256) -> EpisodeDigest:
    return EpisodeDigest(
        env_id="CartPole-v1",
        episodes=n,
        total_steps=n * 100,
        raw_returns=[float(i) for i in range(n)],
        lengths=list(range(100, 100 + n)),
        episode_ids=[f"ep{i:04d}" for i in range(n)],
        action_names=["LEFT", "RIGHT"],
        recent_rewards=[1.0] * 256,
    )


def test_a_context_error_trims_the_history_and_keeps_the_dialect(openai_stub: OpenAIStub) -> None:
    digest = long_digest()
    rules = RulesPlanner().analyze(digest).value
    openai_stub.script(error_reply(400, OPENAI_CONTEXT), chat_reply(to_wire(rules)))
    planner = make(openai_stub)
    planned = planner.analyze(digest)
    assert planned.call.outcome == "ok" and planned.call.attempts == 2
    first, second = openai_stub.requests
    assert first.response_format == second.response_format  # not read as a dialect rejection
    assert size(second.messages) < size(first.messages)
    assert second.body["max_tokens"] <= 1024  # at most half the context for the answer
    data = json.loads(second.messages[1]["content"].split("<data>\n")[1].split("\n</data>")[0])
    assert data["raw_returns"][-1] == 255.0  # the newest history is kept
    assert len(data["raw_returns"]) < 256
    assert data["action_names"] == ["LEFT", "RIGHT"]  # names are never cut
    assert planner.endpoint.n_ctx == 2048


def test_llama_server_context_error_is_read_from_its_fields(openai_stub: OpenAIStub) -> None:
    from openai_stub import Reply

    digest = long_digest()
    openai_stub.script(
        Reply(400, LLAMA_SERVER_CONTEXT), chat_reply(to_wire(RulesPlanner().analyze(digest).value))
    )
    planner = make(openai_stub)
    assert planner.analyze(digest).call.outcome == "ok"
    assert planner.endpoint.n_ctx == 8192
    first, second = openai_stub.requests
    assert size(second.messages) < size(first.messages)


def test_a_known_context_trims_before_sending(openai_stub: OpenAIStub) -> None:
    digest = long_digest()
    openai_stub.script(chat_reply(to_wire(RulesPlanner().analyze(digest).value)))
    planned = make(openai_stub, context_tokens=8192).analyze(digest)
    assert planned.call.attempts == 1
    (request,) = openai_stub.requests
    # three characters a token, until a server counts them
    assert request.body["max_tokens"] <= 4096
    assert size(request.messages) <= 3 * (8192 - request.body["max_tokens"])
    assert size(request.messages) < size(analysis_messages(digest))


def test_a_prompt_that_cannot_fit_falls_back_saying_so(openai_stub: OpenAIStub) -> None:
    planned = make(openai_stub, context_tokens=256, max_tokens=64).strategy(CTX)
    assert planned.call.outcome == "fallback" and planned.call.attempts == 0
    assert (planned.call.fallback_reason or "").startswith("context: ")
    assert openai_stub.requests == []


def test_fit_cuts_history_lists_oldest_first_and_nothing_else() -> None:
    messages = strategy_messages(
        CTX.model_copy(update={"recent_rewards": [float(i) for i in range(256)]})
    )
    fitted = fit(messages, size(messages) - 500)
    assert fitted is not None and size(fitted) <= size(messages) - 500
    assert fitted[0] == messages[0]  # the instructions stay
    data = json.loads(fitted[1]["content"].split("<data>\n")[1].split("\n</data>")[0])
    assert data["recent_rewards"][-1] == 255.0 and len(data["recent_rewards"]) < 256
    assert data["action_names"] == CTX.action_names and "recent_rewards" in HISTORY
    assert fit(messages, 100) is None  # the instructions alone are longer


# --------------------------------------------------------------------------- lenient parsing


def test_control_characters_inside_strings_are_accepted(openai_stub: OpenAIStub) -> None:
    text = json.dumps(to_wire(GOOD)).replace("lean left", "lean\nleft\tnow")
    openai_stub.script(chat_reply(text))
    planned = make(openai_stub).strategy(CTX)
    assert planned.call.outcome == "ok" and planned.value.rationale == "lean\nleft\tnow"
