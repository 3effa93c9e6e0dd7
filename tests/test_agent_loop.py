"""The hierarchical loop: when the planner is asked, when answers take effect, what is recorded."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from openai_stub import OpenAIStub, chat_reply, openai_stub_fixture

from hybrid_agent import planning as planning_module
from hybrid_agent.agent import EpisodeCancelled, HybridAgent, _Frames
from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import (
    Analysis,
    Cadence,
    Curriculum,
    EpisodeDigest,
    Planned,
    PlannerCall,
    PlannerMode,
    PlanningContext,
    RewardSpec,
    RewardTerm,
    Strategy,
    TaskInfo,
)
from hybrid_agent.envs import describer_for, make_env
from hybrid_agent.executor.config import get_preset
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.networks import build_q_network
from hybrid_agent.planner.llm import LLMPlanner
from hybrid_agent.planner.rules import RulesPlanner

__all__ = ["openai_stub_fixture"]  # the `openai_stub` fixture
ACTIONS = ["LEFT", "RIGHT"]


def cartpole_executor(seed: int = 0) -> Executor:
    torch.manual_seed(seed)
    net = build_q_network(get_preset("cartpole"), (4,), 2).eval()
    return Executor(networks={"default": net}, action_names=ACTIONS, seed=seed)


class ScriptedPlanner:
    """Answers strategies from a function of the context; records what it was asked."""

    name = "scripted"

    def __init__(
        self, answer: Callable[[PlanningContext], Strategy], *, gate: threading.Event | None = None
    ) -> None:
        self.answer = answer
        self.gate = gate  # when set: block each call until the gate opens
        self.asked: list[PlanningContext] = []
        self.answered = 0
        self._rules = RulesPlanner()

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        self.asked.append(ctx)
        if self.gate is not None:
            self.gate.wait(timeout=30)
        value = self.answer(ctx)
        self.answered += 1
        return Planned(value, PlannerCall(capability="strategy", backend="llm", latency_ms=1.0))

    def wait_answered(self, n: int) -> None:
        """Block (releasing the GIL) until ``n`` answers were returned, then a little longer
        so the worker thread can hand the last one to its future."""
        deadline = time.monotonic() + 30
        while self.answered < n:
            assert time.monotonic() < deadline, "planner never answered"
            time.sleep(0.001)
        time.sleep(0.05)

    def reward_shaping(self, task: TaskInfo) -> Planned[RewardSpec]:
        return self._rules.reward_shaping(task)

    def curriculum(self, task: TaskInfo) -> Planned[Curriculum]:
        return self._rules.curriculum(task)

    def analyze(self, digest: EpisodeDigest) -> Planned[Analysis]:
        return self._rules.analyze(digest)


class LivesEnv(gym.Env[np.ndarray, int]):
    """A scripted env: float obs, 2 actions, a life lost at the given steps, fixed length.

    ``on_step(n)`` runs inside each step (n = steps taken so far, after this one).
    """

    def __init__(
        self,
        *,
        length: int = 40,
        life_lost_at: tuple[int, ...] = (),
        on_step: Callable[[int], None] | None = None,
    ) -> None:
        self.observation_space = gym.spaces.Box(-10, 10, (4,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.length = length
        self.life_lost_at = life_lost_at
        self.on_step = on_step
        self.n = 0
        self.lives = 3

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.n, self.lives = 0, 3
        return self._obs(), {"lives": self.lives, "life_lost": False}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.n += 1
        lost = self.n in self.life_lost_at
        self.lives -= int(lost)
        if self.on_step is not None:
            self.on_step(self.n)
        info = {"lives": self.lives, "life_lost": lost, "raw_reward": float(action)}
        return self._obs(), float(action) * 2.0, False, self.n >= self.length, info

    def _obs(self) -> np.ndarray:
        return np.array([np.sin(self.n), np.cos(self.n), 0.1 * self.n, 0.0], np.float32)


def make_agent(
    planner: Any,
    *,
    mode: PlannerMode = "sync",
    every_n: int = 10,
    deadline_s: float = 2.0,
    **kwargs: Any,
) -> HybridAgent:
    return HybridAgent(
        executor=cartpole_executor(),
        planner=planner,
        env_id="CartPole-v1",
        cadence=Cadence(every_n=every_n, mode=mode, deadline_s=deadline_s),
        **kwargs,
    )


def test_sync_requests_at_start_and_every_n() -> None:
    planner = ScriptedPlanner(lambda ctx: Strategy(horizon=100))
    record = make_agent(planner).run_episode(LivesEnv(length=35), seed=0)
    assert [c.step for c in planner.asked] == [0, 10, 20, 30]
    assert [c.event for c in planner.asked] == ["episode_start", "periodic", "periodic", "periodic"]
    assert [s.step for s in record.strategies] == [0, 10, 20, 30]
    assert [(c.requested_at_step, c.effective_step) for c in record.planner_calls] == [
        (0, 0),
        (10, 10),
        (20, 20),
        (30, 30),
    ]
    assert record.length == 35 and record.truncated and not record.terminated
    # raw reward comes from info["raw_reward"], the returned (shaped) reward is kept apart
    np.testing.assert_array_equal(record.steps["shaped_rewards"], 2 * record.steps["rewards"])
    assert record.steps["lives"].tolist() == [3] * 35


def test_allowed_actions_strategy_shows_in_actions_under_exploration() -> None:
    def answer(ctx: PlanningContext) -> Strategy:
        side = "LEFT" if ctx.step % 20 == 0 else "RIGHT"
        return Strategy(allowed_actions=[side], horizon=10, rationale=f"only {side}")

    agent = make_agent(ScriptedPlanner(answer), explore=0.5)
    record = agent.run_episode(LivesEnv(length=40), seed=1)
    actions = record.steps["actions"]
    for start, side in ((0, 0), (10, 1), (20, 0), (30, 1)):
        assert set(actions[start : start + 10].tolist()) == {side}
    assert [s.strategy.allowed_actions for s in record.strategies] == [
        ["LEFT"],
        ["RIGHT"],
        ["LEFT"],
        ["RIGHT"],
    ]
    # without a strategy the same executor and exploration use both actions
    free = make_agent(ScriptedPlanner(lambda ctx: Strategy()), explore=0.5)
    assert set(free.run_episode(LivesEnv(length=40), seed=1).steps["actions"].tolist()) == {0, 1}


def test_strategy_expires_after_its_horizon() -> None:
    planner = ScriptedPlanner(lambda ctx: Strategy(allowed_actions=["RIGHT"], horizon=3))
    record = make_agent(planner, explore=1.0).run_episode(LivesEnv(length=20), seed=0)
    timeline = [(s.step, s.source) for s in record.strategies]
    assert timeline == [(0, "llm"), (3, "expired"), (10, "llm"), (13, "expired")]
    actions = record.steps["actions"]
    assert set(actions[0:3].tolist()) == {1} and set(actions[10:13].tolist()) == {1}
    assert set(actions[3:10].tolist()) == {0, 1}  # epsilon 1 over both actions once free


def test_life_lost_triggers_a_request_at_the_next_step() -> None:
    planner = ScriptedPlanner(lambda ctx: Strategy())
    record = make_agent(planner, every_n=100).run_episode(
        LivesEnv(length=30, life_lost_at=(5, 17)), seed=0
    )
    assert [(c.step, c.event, c.lives) for c in planner.asked] == [
        (0, "episode_start", 3),
        (5, "life_lost", 2),
        (17, "life_lost", 1),
    ]
    assert record.lives_lost == 2


def test_async_planner_does_not_hold_up_steps() -> None:
    gate = threading.Event()
    planner = ScriptedPlanner(lambda ctx: Strategy(allowed_actions=["RIGHT"]), gate=gate)

    def on_step(n: int) -> None:
        if n == 30:  # the answer can only arrive after 30 steps were taken without it
            gate.set()
            planner.wait_answered(1)

    agent = make_agent(planner, mode="async", every_n=1000, deadline_s=600)
    record = agent.run_episode(LivesEnv(length=200, on_step=on_step), seed=0)
    assert record.length == 200
    first = record.strategies[0]
    assert first.requested_at_step == 0 and first.step >= 30  # steps 0..29 went on without it
    call = record.planner_calls[0]
    assert call.requested_at_step == 0 and call.effective_step == first.step
    in_force = record.steps["actions"][first.step : first.step + first.strategy.horizon]
    assert set(in_force.tolist()) == {1}


def test_async_deadline_lets_rules_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [0.0]
    monkeypatch.setattr(planning_module, "monotonic", lambda: clock[0])
    gate = threading.Event()
    planner = ScriptedPlanner(lambda ctx: Strategy(allowed_actions=["LEFT"]), gate=gate)

    def on_step(n: int) -> None:
        clock[0] = n * 0.01  # each step takes 10 ms of (fake) time
        if n == 10:
            gate.set()
            planner.wait_answered(1)  # the late answer, abandoned at step 6
        if n == 25:
            planner.wait_answered(2)  # the answer to the request made at step 20

    agent = make_agent(planner, mode="async", every_n=20, deadline_s=0.055)
    record = agent.run_episode(LivesEnv(length=40, on_step=on_step), seed=0)
    fallback = record.strategies[0]
    assert (fallback.step, fallback.source, fallback.requested_at_step) == (
        6,
        "fallback:deadline",
        0,
    )
    assert fallback.strategy == RulesPlanner().strategy(planner.asked[0]).value
    calls = record.planner_calls
    assert calls[0].backend == "rules" and calls[0].outcome == "fallback"
    assert "deadline" in (calls[0].fallback_reason or "")
    # the late answer is recorded without taking effect; the next request is answered in time
    late = [c for c in calls if c.backend == "llm" and c.effective_step is None]
    assert [c.requested_at_step for c in late] == [0]
    on_time = [c for c in calls if c.backend == "llm" and c.effective_step is not None]
    assert on_time and on_time[0].requested_at_step == 20 and on_time[0].effective_step > 20


def test_invalid_strategy_falls_back_to_rules() -> None:
    planner = ScriptedPlanner(lambda ctx: Strategy(allowed_actions=["JUMP"]))
    record = make_agent(planner).run_episode(LivesEnv(length=5), seed=0)
    assert record.strategies[0].source == "fallback:invalid"
    assert "JUMP" in (record.planner_calls[0].fallback_reason or "")


def test_a_failing_planner_falls_back_to_rules() -> None:
    def broken(ctx: PlanningContext) -> Strategy:
        raise ConnectionError("endpoint gone")

    record = make_agent(ScriptedPlanner(broken)).run_episode(LivesEnv(length=12), seed=0)
    assert [s.source for s in record.strategies] == ["fallback:error", "fallback:error"]
    call = record.planner_calls[0]
    assert call.outcome == "fallback" and "endpoint gone" in (call.fallback_reason or "")
    assert record.length == 12


def test_should_stop_cancels_the_episode() -> None:
    agent = make_agent(ScriptedPlanner(lambda ctx: Strategy()))
    env = LivesEnv(length=100)
    with pytest.raises(EpisodeCancelled):
        agent.run_episode(env, seed=0, should_stop=lambda: env.n >= 7)
    assert env.n == 7


def test_real_cartpole_episode_with_shaping_and_features() -> None:
    spec = RewardSpec(terms=[RewardTerm(signal="step", weight=-0.5)])
    env = make_env("CartPole-v1", reward_spec=spec)
    agent = make_agent(RulesPlanner(), describer=describer_for("CartPole-v1"))
    record = agent.run_episode(env, seed=4, max_steps=50)
    assert record.raw_return == pytest.approx(record.length)
    assert record.shaped_return == pytest.approx(0.5 * record.length)
    assert set(record.features) == set(describer_for("CartPole-v1").feature_names)
    assert len(record.features["pole_angle"]) == record.length
    assert (record.steps["lives"] == -1).all()  # CartPole has no lives
    assert len(set(record.steps["obs_hash"].tolist())) == record.length
    q = record.steps
    assert (q["q_max"] >= q["q_mean"]).all() and (q["q_max"] >= q["q_taken"]).all()


def test_frames_stay_bounded() -> None:
    frames = _Frames(limit=8)
    for i in range(100):
        frames.add(np.full((2, 2, 3), i, np.uint8))
    kept = [int(f[0, 0, 0]) for f in frames.frames]
    assert len(kept) < 8 and kept == sorted(kept) and kept[0] == 0
    assert len({b - a for a, b in itertools.pairwise(kept)}) == 1  # evenly spaced


@pytest.fixture
def stub_planner_settings(openai_stub: OpenAIStub) -> Iterator[PlannerSettings]:
    yield PlannerSettings(kind="llm", base_url=openai_stub.base_url, model="stub", timeout_s=10)


def test_replay_with_the_reply_cache_gives_the_same_actions(
    openai_stub: OpenAIStub, stub_planner_settings: PlannerSettings, tmp_path: Path
) -> None:
    def reply(body: dict[str, Any]) -> Any:
        n = len(openai_stub.requests)
        side = ACTIONS[n % 2]
        return chat_reply(Strategy(allowed_actions=[side], epsilon=0.2, horizon=8))

    openai_stub.default = reply

    def run() -> Any:
        planner = LLMPlanner(settings=stub_planner_settings, cache_dir=tmp_path / "cache")
        agent = HybridAgent(
            executor=cartpole_executor(seed=5),
            env_id="CartPole-v1",
            planner=planner,
            cadence=Cadence(every_n=8, mode="sync"),
            explore=0.3,
        )
        try:
            return agent.run_episode(make_env("CartPole-v1"), seed=11, max_steps=60)
        finally:
            planner.close()

    first = run()
    asked = len(openai_stub.requests)
    assert asked == len(first.planner_calls) >= 2
    assert not any(c.cache_hit for c in first.planner_calls)
    openai_stub.default = None  # the endpoint now answers 500: only the cache can answer
    second = run()
    assert len(openai_stub.requests) == asked  # no HTTP at all
    assert all(c.cache_hit and c.backend == "llm" for c in second.planner_calls)
    np.testing.assert_array_equal(first.steps["actions"], second.steps["actions"])
    assert [s.strategy for s in first.strategies] == [s.strategy for s in second.strategies]
    # and the strategies did steer the actions
    for change in first.strategies:
        if change.strategy.allowed_actions:
            side = ACTIONS.index(change.strategy.allowed_actions[0])
            window = first.steps["actions"][change.step : change.step + 8]
            assert set(window.tolist()) <= {side}
