"""``PlanningLoop`` driven step by step, as sessions and the training strategist drive it:
events from lives, features measured when needed, bounded history, no planner, at most one
call in flight."""

from __future__ import annotations

import threading
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from hybrid_agent import planning as planning_module
from hybrid_agent.contracts import (
    Cadence,
    Condition,
    Lookahead,
    Planned,
    PlannerCall,
    PlanningContext,
    Strategy,
    StrategyRule,
)
from hybrid_agent.envs import describer_for
from hybrid_agent.planner.rules import RulesPlanner
from hybrid_agent.planning import Measure, PlanningLoop

ACTIONS = ["LEFT", "RIGHT"]
OBS = np.array([0.1, 0.2, 0.3, 0.4], np.float32)


class Answers(RulesPlanner):
    """Answers every request with ``strategy``; remembers what it was told."""

    def __init__(self, strategy: Strategy) -> None:
        super().__init__()
        self.answer = strategy
        self.asked: list[PlanningContext] = []

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        self.asked.append(ctx)
        return Planned(self.answer, super().strategy(ctx).call)


class CountingDescriber:
    """CartPole's describer, counting its calls."""

    def __init__(self) -> None:
        self.inner = describer_for("CartPole-v1")
        self.calls = 0

    @property
    def feature_names(self) -> list[str]:
        return self.inner.feature_names

    @property
    def feature_ranges(self) -> dict[str, tuple[float, float]]:
        return self.inner.feature_ranges

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]:
        self.calls += 1
        return self.inner.features(env, obs)


def make_loop(
    planner: Any,
    *,
    every_n: int = 100,
    measure: Measure = "every_step",
    keep: int | None = None,
    describer: Any = None,
    on_call: Any = None,
) -> PlanningLoop:
    return PlanningLoop(
        planner=planner,
        env_id="CartPole-v1",
        action_names=ACTIONS,
        skills=["default"],
        describer=describer or describer_for("CartPole-v1"),
        cadence=Cadence(every_n=every_n, mode="sync"),
        measure=measure,
        keep=keep,
        on_call=on_call,
    )


RIGHT_WHEN_TILTED = Strategy(
    rules=[
        StrategyRule(
            when=[Condition(feature="pole_angle", op=">", value=0.0)],
            allowed_actions=["RIGHT"],
        )
    ],
    horizon=1000,
)


def test_a_drop_in_reported_lives_is_a_lost_life() -> None:
    planner = Answers(Strategy(horizon=1000))
    loop = make_loop(planner)
    loop.begin()
    for step, lives in enumerate([3, 3, 2, 2]):
        loop.observe(OBS, reward=float(step) if step else None, info={"lives": lives})
        assert loop.before_step().step == step
        loop.taken(step % 2)
    assert [(c.event, c.step, c.lives) for c in planner.asked] == [
        ("episode_start", 0, 3),
        ("life_lost", 2, 2),
    ]
    assert planner.asked[1].recent_rewards == [1.0, 2.0]
    assert planner.asked[1].recent_actions == {"LEFT": 1, "RIGHT": 1}


def test_a_game_without_lives_reports_none() -> None:
    planner = Answers(Strategy())
    loop = make_loop(planner)
    loop.begin({"lives": 0}, obs=OBS)
    loop.before_step()
    loop.after_step(0, 1.0, {"lives": 0, "life_lost": False}, obs=OBS)
    assert loop.lives is None and planner.asked[0].lives is None


def test_on_demand_features_are_measured_for_requests_and_rules_only() -> None:
    describer = CountingDescriber()
    loop = make_loop(
        Answers(Strategy(horizon=1000)), every_n=5, measure="on_demand", describer=describer
    )
    loop.begin(obs=OBS)
    for _ in range(20):
        planned = loop.before_step()
        assert planned.features is None  # no rules: the executor needs none
        loop.after_step(0, 1.0, {}, obs=OBS)
    assert describer.calls == 4  # one per request: steps 0, 5, 10, 15

    describer = CountingDescriber()
    loop = make_loop(Answers(RIGHT_WHEN_TILTED), measure="on_demand", describer=describer)
    loop.begin(obs=OBS)
    for _ in range(10):
        planned = loop.before_step()
        assert planned.features is not None and planned.features["pole_angle"] == pytest.approx(0.3)
        loop.after_step(1, 1.0, {}, obs=OBS)
    assert describer.calls == 10  # once per step, shared by the request and the rules

    # a lookahead without rules needs them too: its conditions read them
    look = Lookahead(
        when=[Condition(feature="pole_angle", op=">", value=0.0)],
        probe_actions=["LEFT"],
        idle_action="RIGHT",
    )
    describer = CountingDescriber()
    loop = make_loop(
        Answers(Strategy(lookahead=look, horizon=1000)), measure="on_demand", describer=describer
    )
    loop.begin(obs=OBS)
    for _ in range(10):
        planned = loop.before_step()
        assert planned.features is not None
        loop.after_step(1, 1.0, {}, obs=OBS)
    assert describer.calls == 10


def test_every_step_measures_each_observation_once() -> None:
    describer = CountingDescriber()
    loop = make_loop(Answers(RIGHT_WHEN_TILTED), measure="every_step", describer=describer)
    loop.begin(obs=OBS)
    for _ in range(6):
        loop.before_step()
        loop.after_step(1, 1.0, {}, obs=OBS)
        loop.features()
    assert describer.calls == 7  # the first observation and each step's next one


def test_sent_features_feed_the_rules_and_unknown_names_are_refused() -> None:
    loop = make_loop(Answers(RIGHT_WHEN_TILTED), measure="never")
    loop.begin()
    loop.observe(OBS, features={"pole_angle": -0.5})
    assert loop.before_step().features == {"pole_angle": -0.5}
    loop.observe(OBS)  # nothing sent: the last features hold
    assert loop.before_step().features == {"pole_angle": -0.5}
    with pytest.raises(ValueError, match=r"ball_x"):
        loop.check_features({"ball_x": 1.0})


def test_kept_history_is_bounded_to_the_newest() -> None:
    calls: list[PlannerCall] = []
    loop = make_loop(Answers(Strategy()), every_n=1, keep=4, on_call=calls.append)
    loop.begin(obs=OBS)
    for _ in range(50):
        loop.before_step()
        loop.after_step(0, 1.0, {}, obs=OBS)
    assert len(calls) == 50  # every call is still heard
    assert 4 <= len(loop.calls) <= 8 and 4 <= len(loop.strategies) <= 8
    assert loop.calls[-1] == calls[-1] and loop.strategies[-1].step == 49


def test_without_a_planner_the_loop_only_counts() -> None:
    describer = CountingDescriber()
    loop = make_loop(None, measure="on_demand", describer=describer)
    loop.begin({"lives": 3}, obs=OBS)
    steps = []
    for _ in range(5):
        planned = loop.before_step()
        assert (planned.strategy, planned.source, planned.features) == (None, None, None)
        steps.append(planned.step)
        loop.after_step(0, 1.0, {"lives": 3}, obs=OBS)
    assert steps == list(range(5)) and loop.step == 5
    assert describer.calls == 0 and loop.calls == [] and loop.strategies == []


def test_joining_an_episode_late_counts_from_its_step() -> None:
    planner = Answers(Strategy())
    loop = make_loop(planner, every_n=10)
    loop.begin(obs=OBS, step=7)
    for _ in range(12):
        loop.before_step()
        loop.after_step(0, 1.0, {}, obs=OBS)
    assert [(c.event, c.step) for c in planner.asked] == [("episode_start", 7), ("periodic", 17)]


class Blocking(Answers):
    """Answers only once ``gate`` is set; counts the calls started and the most in flight."""

    def __init__(self, strategy: Strategy) -> None:
        super().__init__(strategy)
        self.gate = threading.Event()
        self.lock = threading.Lock()
        self.started = 0
        self.running = 0
        self.most_running = 0

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        with self.lock:
            self.started += 1
            self.running += 1
            self.most_running = max(self.most_running, self.running)
        try:
            assert self.gate.wait(timeout=60), "the test never released the planner"
            return super().strategy(ctx)
        finally:
            with self.lock:
                self.running -= 1


def async_loop(
    planner: Any,
    *,
    deadline_s: float = 600.0,
    keep: int | None = None,
    finish_wait_s: float = 30.0,
    on_call: Any = None,
) -> PlanningLoop:
    return PlanningLoop(
        planner=planner,
        env_id="CartPole-v1",
        action_names=ACTIONS,
        skills=["default"],
        describer=describer_for("CartPole-v1"),
        cadence=Cadence(
            every_n=5, mode="async", deadline_s=deadline_s, finish_wait_s=finish_wait_s
        ),
        keep=keep,
        on_call=on_call,
    )


def step_until(loop: PlanningLoop, done: Any) -> None:
    """Step ``loop`` until ``done()`` (the planner's thread gets there on its own time)."""
    for _ in range(100_000):
        if done():
            return
        loop.before_step()
        loop.after_step(0, 1.0, {}, obs=OBS)
        time.sleep(0.001)
    raise AssertionError("never got there")


def test_restarting_episodes_never_puts_a_second_call_in_flight() -> None:
    planner = Blocking(Strategy(allowed_actions=["RIGHT"], horizon=1000))
    loop = async_loop(planner, keep=4)
    try:
        for _ in range(10):  # a session acting with episode_start=true, again and again
            loop.begin(obs=OBS)
            planned = loop.before_step()
            assert len(loop._abandoned) <= 1
        assert planner.started == 1 and planner.most_running == 1
        # the held request was answered by the fallback at once, the first step of the episode
        assert planned.source == "fallback:held"
        assert planned.strategy is not None and planned.strategy != planner.answer
        planner.gate.set()  # the first call ends; the held request goes out, fresh
        step_until(loop, lambda: planner.started == 2)
        assert planner.most_running == 1
        assert planner.asked[1].event == "episode_start"
        step_until(loop, lambda: loop.current == planner.answer)
    finally:
        planner.gate.set()
        loop.finish()


def test_past_its_deadline_a_call_still_holds_the_next_request(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = [0.0]
    monkeypatch.setattr(planning_module, "monotonic", lambda: clock[0])
    planner = Blocking(Strategy(allowed_actions=["RIGHT"], horizon=1000))
    loop = async_loop(planner, deadline_s=1.0, keep=4)
    try:
        loop.begin(obs=OBS)
        for step in range(200):  # every step is 1 s: each request is past its deadline at once
            clock[0] = float(step)
            loop.before_step()
            loop.after_step(0, 1.0, {}, obs=OBS)
            assert len(loop._abandoned) <= 1
        assert planner.started == 1 and planner.most_running == 1
        sources = {s.source for s in loop.strategies}
        assert sources <= {"fallback:deadline", "fallback:held", "expired"}
    finally:
        planner.gate.set()
        loop.finish()


# --------------------------------------------------------------------------- every call recorded


def release_when_started(planner: Blocking) -> threading.Thread:
    """Open the planner's gate once its call has started (from another thread)."""

    def run() -> None:
        deadline = time.monotonic() + 60
        while planner.started == 0 and time.monotonic() < deadline:
            time.sleep(0.001)
        planner.gate.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_call_running_when_the_episode_ends_is_waited_for_and_recorded() -> None:
    planner = Blocking(Strategy(allowed_actions=["RIGHT"], horizon=1000))
    heard: list[PlannerCall] = []
    loop = async_loop(planner, finish_wait_s=60, on_call=heard.append)
    loop.begin(obs=OBS)
    loop.before_step()  # the request goes out; the episode ends before any answer
    release_when_started(planner)
    loop.finish()  # waits for it
    (call,) = loop.calls
    assert call.outcome == "ok" and call.effective_step is None and call.requested_at_step == 0
    assert heard == [call]


def test_a_call_still_running_after_the_wait_is_recorded_as_abandoned() -> None:
    planner = Blocking(Strategy(allowed_actions=["RIGHT"], horizon=1000))
    heard: list[PlannerCall] = []
    loop = async_loop(planner, finish_wait_s=0.0, on_call=heard.append)
    try:
        loop.begin(obs=OBS)
        for _ in range(3):
            loop.before_step()
            loop.after_step(0, 1.0, {}, obs=OBS)
        loop.finish()
        (call,) = loop.calls
        assert call.outcome == "abandoned" and call.effective_step is None
        assert call.requested_at_step == 0 and call.latency_ms >= 0
        assert (call.fallback_reason or "").startswith("abandoned: still running")
        assert heard == [call]
    finally:
        planner.gate.set()


def test_a_new_episode_does_not_wait_and_records_the_late_call_when_it_is_done() -> None:
    planner = Blocking(Strategy(allowed_actions=["RIGHT"], horizon=1000))
    loop = async_loop(planner, keep=8)  # a session: it restarts episodes, it never ends
    try:
        loop.begin(obs=OBS)
        loop.before_step()
        loop.begin(obs=OBS)  # does not block on the running call
        assert loop.calls == []
        planner.gate.set()
        step_until(
            loop,
            lambda: any(
                c.requested_at_step == 0 and c.backend == "rules" and c.effective_step is None
                for c in loop.calls
            ),
        )
    finally:
        planner.gate.set()
        loop.finish()
