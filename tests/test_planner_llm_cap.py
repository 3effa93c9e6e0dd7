"""The service-wide cap on LLM calls in flight (``planner.max_concurrent_calls``).

The loopback stub (tests/openai_stub.py) holds its replies open, so calls stay in flight for as
long as the test needs; nothing here depends on how long anything takes.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator

import pytest
from openai_stub import (  # noqa: F401  (openai_stub_fixture registers the `openai_stub` fixture)
    OpenAIStub,
    chat_reply,
    openai_stub_fixture,
)
from pydantic import ValidationError
from waiting import wait_until

from hybrid_agent.config import PlannerSettings, get_settings
from hybrid_agent.contracts import Planned, PlanningContext, Strategy
from hybrid_agent.planner import LLMPlanner, RulesPlanner
from hybrid_agent.planner.factory import make_planner
from hybrid_agent.planner.wire import to_wire

CTX = PlanningContext(
    env_id="CartPole-v1",
    step=10,
    features={"pole_angle": 0.05, "pole_velocity": 0.1},
    action_names=["LEFT", "RIGHT"],
)
LLM_ANSWER = Strategy(action_bias={"RIGHT": 0.7}, horizon=8, rationale="Lean right.")
RULES_ANSWER = RulesPlanner().strategy(CTX).value


@pytest.fixture
def held(openai_stub: OpenAIStub) -> Iterator[threading.Event]:
    """Every reply of the stub is the LLM answer, held open until the event is set."""
    release = threading.Event()
    openai_stub.default = dataclasses.replace(chat_reply(to_wire(LLM_ANSWER)), hold=release)
    yield release
    release.set()  # never leave the stub holding a reply


def settings_for(stub: OpenAIStub, cap: int) -> PlannerSettings:
    return PlannerSettings(
        kind="llm", base_url=stub.base_url, max_retries=0, timeout_s=60, max_concurrent_calls=cap
    )


def in_thread(planner: LLMPlanner, out: list[Planned[Strategy]]) -> threading.Thread:
    thread = threading.Thread(target=lambda: out.append(planner.strategy(CTX)), daemon=True)
    thread.start()
    return thread


def test_calls_past_the_service_cap_answer_with_rules_at_once(
    openai_stub: OpenAIStub, held: threading.Event
) -> None:
    settings = settings_for(openai_stub, cap=2)
    # One planner per episode, session or analysis, all made by the factory from the
    # service's settings: they share its two slots.
    planners = [make_planner(settings, kind="llm") for _ in range(5)]
    assert all(isinstance(p, LLMPlanner) for p in planners)
    llm = [p for p in planners if isinstance(p, LLMPlanner)]
    first: list[Planned[Strategy]] = []
    threads = [in_thread(p, first) for p in llm[:2]]
    wait_until(lambda: len(openai_stub.requests) == 2, "both calls reached the endpoint")
    assert llm[0].slots is llm[4].slots and llm[0].slots.in_flight == 2

    # Both slots are held: the other planners' calls answer with rules on this thread, now,
    # without a request — the held calls can't end before `held` is set, so this is not luck.
    for planner in llm[2:]:
        planned = planner.strategy(CTX)
        call = planned.call
        assert call.outcome == "fallback" and planned.value == RULES_ANSWER
        assert call.fallback_reason is not None and call.fallback_reason.startswith("busy"), call
        assert "max_concurrent_calls" in call.fallback_reason and call.attempts == 0
        assert planner.calls_used == 0  # nothing spent of its budget
    assert len(openai_stub.requests) == 2

    held.set()
    for thread in threads:
        thread.join(timeout=60)
    assert [p.call.outcome for p in first] == ["ok", "ok"]
    assert all(p.value == LLM_ANSWER for p in first)
    assert llm[0].slots.in_flight == 0

    # The slots are free again: the next call goes to the endpoint.
    again = llm[4].strategy(CTX)
    assert again.call.outcome == "ok" and again.value == LLM_ANSWER
    assert len(openai_stub.requests) == 3


def test_a_call_that_fails_gives_its_slot_back(openai_stub: OpenAIStub) -> None:
    settings = settings_for(openai_stub, cap=1)
    planner = make_planner(settings, kind="llm")
    assert isinstance(planner, LLMPlanner)
    # No script and no default: the stub answers 500, the call falls back (no retries).
    planned = planner.strategy(CTX)
    assert planned.call.outcome == "fallback"
    assert planned.call.fallback_reason == "server_error: 500"
    assert planner.slots.in_flight == 0
    openai_stub.default = chat_reply(to_wire(LLM_ANSWER))
    assert planner.strategy(CTX).call.outcome == "ok"


def test_each_service_has_its_own_slots(openai_stub: OpenAIStub, held: threading.Event) -> None:
    ours = make_planner(settings_for(openai_stub, cap=1), kind="llm")
    theirs = make_planner(settings_for(openai_stub, cap=1), kind="llm")  # another settings object
    assert isinstance(ours, LLMPlanner) and isinstance(theirs, LLMPlanner)
    out: list[Planned[Strategy]] = []
    threads = [in_thread(ours, out), in_thread(theirs, out)]
    wait_until(lambda: len(openai_stub.requests) == 2, "one call of each service in flight")
    held.set()
    for thread in threads:
        thread.join(timeout=60)
    assert [p.call.outcome for p in out] == ["ok", "ok"]


@pytest.mark.parametrize("value", [0, -1, 1025, "many"])
def test_the_cap_is_validated_and_the_error_names_the_field(value: object) -> None:
    with pytest.raises(ValidationError) as error:
        get_settings(planner={"max_concurrent_calls": value})
    assert error.value.errors()[0]["loc"] == ("planner", "max_concurrent_calls")


def test_the_cap_is_read_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HYBRID_AGENT_PLANNER__MAX_CONCURRENT_CALLS", "3")
    assert get_settings().planner.max_concurrent_calls == 3
