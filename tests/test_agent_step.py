"""`AgentStep`: one decision per step, the same whichever half-way point a caller splits it at."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from hybrid_agent.contracts import (
    Cadence,
    Condition,
    Lookahead,
    PlannedStep,
    Strategy,
    StrategyRule,
)
from hybrid_agent.envs import make_env
from hybrid_agent.executor import Executor
from hybrid_agent.executor.executor import forward
from hybrid_agent.executor.step import AgentStep
from hybrid_agent.planner import RulesPlanner
from hybrid_agent.planning import PlanningLoop

NAMES = ["LEFT", "RIGHT"]
TILTED = Condition(feature="pole_angle", op=">", value=0.0)


class Linear(nn.Module):
    obs_shape = (4,)
    n_actions = 2

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.layer = nn.Linear(4, 2)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.layer(obs.float())  # type: ignore[no-any-return]


class FixedPlan:
    """A `StepPlan` that answers the same strategy and features every step."""

    def __init__(self, strategy: Strategy | None, features: Mapping[str, float] | None) -> None:
        self.strategy, self.features, self.step = strategy, features, 0
        self.taken_actions: list[int] = []

    def begin(self, info: Any = None, *, env: Any = None, obs: Any = None, step: int = 0) -> None:
        self.step = step

    def before_step(self, step: int | None = None) -> PlannedStep:
        self.step += 1
        return PlannedStep(self.step - 1, self.strategy, "rules", self.features)

    def taken(self, action: int) -> None:
        self.taken_actions.append(action)

    def observe(self, obs: Any = None, **kw: Any) -> None:
        pass

    def after_step(self, action: int, reward: float, info: Any, *, obs: Any = None) -> float:
        self.taken(action)
        return float(reward)

    def finish(self, *, wait: bool = True) -> None:
        pass


def _executor(seed: int = 0) -> Executor:
    return Executor(networks={"default": Linear()}, action_names=NAMES, seed=seed)


def _observations(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    return [rng.standard_normal(4).astype(np.float32) for _ in range(n)]


def test_prepare_then_conclude_decides_as_decide_does() -> None:
    strategy = Strategy(
        action_bias={"RIGHT": 0.5},
        rules=[StrategyRule(when=[TILTED], action_bias={"LEFT": 1.0}, epsilon=0.3)],
    )
    whole = AgentStep(executor=_executor(), plan=FixedPlan(strategy, {"pole_angle": 0.1}))
    split = AgentStep(executor=_executor(), plan=FixedPlan(strategy, {"pole_angle": 0.1}))
    for obs in _observations(200):
        a = whole.decide(obs)
        prepared = split.prepare(obs)
        b = split.conclude(prepared, forward(prepared.act.network, prepared.act.obs[None])[0])
        assert (a.action, a.explored, a.guide, a.step) == (b.action, b.explored, b.guide, b.step)
        assert a.q_values is not None and b.q_values is not None
        np.testing.assert_array_equal(a.q_values, b.q_values)


def test_the_lean_path_draws_as_the_full_one_does() -> None:
    """Training's path (no strategy, no Q-values wanted) skips the forward when it explores,
    but takes the same actions from the same RNG as the full path."""
    lean = AgentStep(executor=_executor(seed=4), q_values=False)
    full = AgentStep(executor=_executor(seed=4))
    for obs in _observations(300):
        a, b = lean.decide(obs, explore=0.5), full.decide(obs, explore=0.5)
        assert (a.action, a.explored, a.step) == (b.action, b.explored, b.step)
        assert b.q_values is not None
        assert a.q_values is None or np.array_equal(a.q_values, b.q_values)
        assert a.q_values is None if a.explored else True


def test_a_lookahead_without_a_copy_of_the_game_is_recorded_as_such() -> None:
    look = Lookahead(when=[TILTED], probe_actions=["LEFT"], idle_action="RIGHT")
    env = make_env("CartPole-v1", seed=0)  # not an ALE game: nothing to copy
    outcomes = {}
    for label, strategy, features in (
        ("no strategy", None, None),
        ("no lookahead", Strategy(), {"pole_angle": 0.1}),
        ("condition false", Strategy(lookahead=look), {"pole_angle": -0.1}),
        ("condition true", Strategy(lookahead=look), {"pole_angle": 0.1}),
    ):
        step = AgentStep(executor=_executor(), plan=FixedPlan(strategy, features))
        step.begin(env=env)
        decision = step.decide(_observations(1)[0])
        assert decision.action == decision.executor_action  # nothing was tried
        outcomes[label] = decision.lookahead
        assert step.lookahead_stats() is None
    assert outcomes == {
        "no strategy": "off",
        "no lookahead": "off",
        "condition false": "not_due",
        "condition true": "no_copy",
    }


def test_an_unknown_lookahead_action_fails_when_the_strategy_is_first_used() -> None:
    look = Lookahead(when=[TILTED], probe_actions=["UP"])
    step = AgentStep(executor=_executor(), plan=FixedPlan(Strategy(lookahead=look), {}))
    with pytest.raises(ValueError, match=r"strategy\.lookahead: unknown action"):
        step.decide(_observations(1)[0])


def test_the_decision_carries_the_planner_call_made_for_its_step() -> None:
    executor = _executor()
    loop = PlanningLoop(
        planner=RulesPlanner(),
        env_id="CartPole-v1",
        action_names=NAMES,
        skills=executor.skills,
        describer=None,
        cadence=Cadence(every_n=3, mode="sync"),
    )
    step = AgentStep(executor=executor, plan=loop)
    step.begin()
    decisions = [step.decide(obs) for obs in _observations(7)]
    with_calls = [d.step for d in decisions if d.planner_call is not None]
    assert with_calls == [0, 3, 6]  # asked at the start, then every 3 steps
    assert all(d.planner_call.backend == "rules" for d in decisions if d.planner_call)
    assert [c.requested_at_step for c in loop.calls] == with_calls
    step.finish()
