"""Conditional rules of a Strategy: bounded data, checked names, first match, per-step masks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from torch import nn

from hybrid_agent.contracts import (
    MAX_CONDITIONS,
    MAX_RULES,
    Condition,
    PlanningContext,
    Strategy,
    StrategyRule,
)
from hybrid_agent.executor import Executor
from hybrid_agent.planner.checks import strategy_problems

NAMES = ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN"]
FEATURES = ["ball_x", "ball_y", "tilted"]


class FixedQ(nn.Module):
    """Q-values that do not depend on the observation: NOOP best, LEFT worst."""

    obs_shape = (2,)
    n_actions = len(NAMES)

    def __init__(self) -> None:
        super().__init__()
        self.q = nn.Parameter(torch.tensor([5.0, 4.0, 3.0, 2.0, 1.0, 0.0]), requires_grad=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q.expand(obs.shape[0], -1)


def executor(seed: int = 0) -> Executor:
    return Executor(networks={"default": FixedQ()}, action_names=NAMES, seed=seed)


OBS = np.zeros(2, dtype=np.float32)


def when(*conditions: tuple[str, str, float]) -> list[Condition]:
    return [Condition(feature=f, op=op, value=v) for f, op, v in conditions]  # type: ignore[arg-type]


def flipper_strategy() -> Strategy:
    return Strategy(
        allowed_actions=["NOOP", "UP", "RIGHT", "LEFT"],
        rules=[
            StrategyRule(when=when(("tilted", "==", 1.0)), allowed_actions=["NOOP"]),
            StrategyRule(
                when=when(("ball_y", ">=", 160.0), ("ball_x", "<", 80.0)),
                action_bias={"LEFT": 1.0},
            ),
            StrategyRule(when=when(("ball_y", ">=", 160.0)), action_bias={"RIGHT": 1.0}),
        ],
    )


# --------------------------------------------------------------------------- schema


def test_rules_are_bounded() -> None:
    rule = StrategyRule(when=when(("ball_y", ">=", 1.0)))
    Strategy(rules=[rule] * MAX_RULES)
    with pytest.raises(ValidationError, match="rules"):
        Strategy(rules=[rule] * (MAX_RULES + 1))
    with pytest.raises(ValidationError, match="when"):
        StrategyRule(when=when(*[("ball_y", ">=", 1.0)] * (MAX_CONDITIONS + 1)))
    with pytest.raises(ValidationError, match="when"):
        StrategyRule(when=[])
    for bad in (
        {"feature": "ball_y", "op": "=>", "value": 1.0},  # not an operator
        {"feature": "ball y; import os", "op": ">=", "value": 1.0},  # not a name
        {"feature": "ball_y", "op": ">=", "value": 1e12},  # out of range
        {"feature": "ball_y", "op": ">=", "value": 1.0, "code": "x"},  # unknown field
    ):
        with pytest.raises(ValidationError):
            Condition.model_validate(bad)
    with pytest.raises(ValidationError):
        StrategyRule(when=when(("ball_y", ">=", 1.0)), action_bias={"LEFT": 2.0})


def test_unknown_features_and_actions_in_rules_are_named() -> None:
    strategy = Strategy(
        rules=[
            StrategyRule(
                when=when(("ball_y", ">=", 1.0), ("ball_z", "<", 3.0)),
                action_bias={"JUMP": 1.0},
                allowed_actions=["NOOP", "DUCK"],
            )
        ]
    )
    problems = strategy.problems(NAMES, [], FEATURES)
    assert "rules[0].when[1].feature: unknown feature 'ball_z'" in problems
    assert "rules[0].action_bias: unknown action 'JUMP'" in problems
    assert "rules[0].allowed_actions: unknown action 'DUCK'" in problems
    assert len(problems) == 3
    # Without known features the names of features are not judged (actions still are).
    assert len(strategy.problems(NAMES, [], None)) == 2
    ctx = PlanningContext(
        env_id="ALE/VideoPinball-v5", action_names=NAMES, features={"ball_y": 1.0}
    )
    assert any("ball_z" in p for p in strategy_problems(strategy, ctx))


def test_rules_round_trip_through_json() -> None:
    strategy = flipper_strategy()
    assert Strategy.model_validate_json(strategy.model_dump_json()) == strategy


# --------------------------------------------------------------------------- evaluation


@pytest.mark.parametrize(
    ("features", "expected"),
    [
        ({"ball_x": 40.0, "ball_y": 170.0, "tilted": 0.0}, "LEFT"),  # rule 2
        ({"ball_x": 120.0, "ball_y": 170.0, "tilted": 0.0}, "RIGHT"),  # rule 3
        ({"ball_x": 40.0, "ball_y": 170.0, "tilted": 1.0}, "NOOP"),  # rule 1 wins: first match
        ({"ball_x": 40.0, "ball_y": 100.0, "tilted": 0.0}, "NOOP"),  # none: strategy's own
        ({"ball_x": 40.0, "tilted": 0.0}, "NOOP"),  # a missing feature is a false condition
        ({"ball_x": 40.0, "ball_y": float("nan"), "tilted": 0.0}, "NOOP"),  # NaN too
        (None, "NOOP"),  # no features at all: no rule holds
    ],
)
def test_first_matching_rule_applies(features: dict[str, float] | None, expected: str) -> None:
    result = executor().act(OBS, flipper_strategy(), features=features)
    assert NAMES[result.action] == expected


def test_rules_are_evaluated_every_step_with_that_steps_features() -> None:
    ex, strategy = executor(), flipper_strategy()
    trajectory = [(40.0, 100.0), (40.0, 165.0), (90.0, 170.0), (90.0, 120.0), (10.0, 199.0)]
    chosen = [
        NAMES[ex.act(OBS, strategy, features={"ball_x": x, "ball_y": y, "tilted": 0.0}).action]
        for x, y in trajectory
    ]
    assert chosen == ["NOOP", "LEFT", "RIGHT", "NOOP", "LEFT"]


def test_rule_fields_left_null_keep_the_strategys_own() -> None:
    strategy = Strategy(
        allowed_actions=["UP", "LEFT"],
        epsilon=0.0,
        action_bias={"LEFT": 1.0},
        rules=[StrategyRule(when=when(("ball_y", ">", 0.0)), epsilon=1.0)],
    )
    ex = executor(seed=3)
    # The rule only changes epsilon: actions stay among the strategy's allowed ones.
    taken = {NAMES[ex.act(OBS, strategy, features={"ball_y": 5.0}).action] for _ in range(200)}
    assert taken == {"UP", "LEFT"}
    # Without the rule the strategy's bias (+1 on LEFT) and epsilon 0 apply.
    assert NAMES[ex.act(OBS, strategy, features={"ball_y": -5.0}).action] == "LEFT"


def test_random_actions_of_a_rule_come_from_its_allowed_actions_only() -> None:
    strategy = Strategy(
        rules=[
            StrategyRule(
                when=when(("ball_y", ">=", 0.0)), allowed_actions=["DOWN", "FIRE"], epsilon=0.5
            )
        ]
    )
    ex = executor(seed=1)
    results = [ex.act(OBS, strategy, features={"ball_y": 1.0}) for _ in range(400)]
    assert {NAMES[r.action] for r in results} == {"DOWN", "FIRE"}
    explored = [r for r in results if r.explored]
    assert 120 < len(explored) < 280  # about half explore
    greedy = {NAMES[r.action] for r in results if not r.explored}
    assert greedy == {"FIRE"}  # the better of the two allowed by Q (FIRE 4 > DOWN 0)
    actions, _ = ex.act_batch(np.zeros((64, 2), np.float32), strategy, features={"ball_y": 1.0})
    assert {NAMES[a] for a in actions} <= {"DOWN", "FIRE"}


def test_a_rule_naming_an_unknown_action_fails_when_first_used() -> None:
    strategy = Strategy(rules=[StrategyRule(when=when(("x", ">", 0.0)), action_bias={"JUMP": 1})])
    with pytest.raises(ValueError, match=r"rules\[0\]\.action_bias: unknown action 'JUMP'"):
        executor().act(OBS, strategy)
