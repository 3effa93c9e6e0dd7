"""A strategy: direction for the executor over the next steps, optionally conditional per step."""

from __future__ import annotations

import operator
from collections.abc import Callable, Mapping, Sequence
from typing import Annotated, Literal

from pydantic import Field

from hybrid_agent.contracts.base import CLAMPS, Answer, Name

ActionBias = dict[Name, Annotated[float, Field(ge=-1.0, le=1.0, json_schema_extra=CLAMPS)]]
Comparison = Literal["<", "<=", ">", ">=", "==", "!="]
MAX_RULES = 8
MAX_CONDITIONS = 4
FEATURE_VALUE_BOUND = 1e9
MAX_LOOKAHEAD_HORIZON = 32
MAX_PROBE_ACTIONS = 3
MAX_PROBE_WAIT = 8
MAX_PROBE_HOLD = 8


CompiledCondition = tuple[str, Callable[[float, float], bool], float]
_COMPARE: dict[str, Callable[[float, float], bool]] = {
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "==": operator.eq,
    "!=": operator.ne,
}


def compile_conditions(conditions: Sequence[Condition]) -> tuple[CompiledCondition, ...]:
    """Conditions as (feature, comparison, value) triples, for :func:`conditions_hold`."""
    return tuple((c.feature, _COMPARE[c.op], c.value) for c in conditions)


def conditions_hold(
    compiled: Sequence[CompiledCondition], features: Mapping[str, float] | None
) -> bool:
    """Whether every condition holds on ``features``: the one definition of a rule's ``when``
    (an unreported feature or NaN makes its condition false; no features, all false)."""
    if features is None:
        return False
    for name, compare, value in compiled:
        x = features.get(name)
        if x is None or not compare(x, value):  # NaN compares false too
            return False
    return True


class Condition(Answer):
    """``feature op value``, e.g. ``ball_y >= 160``; false when the feature is not reported."""

    feature: Name = Field(description="A describer feature of this environment.")
    op: Comparison
    value: float = Field(ge=-FEATURE_VALUE_BOUND, le=FEATURE_VALUE_BOUND)


class StrategyRule(Answer):
    """While every condition holds, its fields replace the strategy's own (null = keep them)."""

    when: list[Condition] = Field(min_length=1, max_length=MAX_CONDITIONS)
    action_bias: ActionBias | None = Field(
        None, max_length=32, description="Replaces the strategy's action_bias; null = keep it."
    )
    allowed_actions: list[Name] | None = Field(
        None, min_length=1, max_length=32, description="Replaces allowed_actions; null = keep."
    )
    epsilon: float | None = Field(
        None, ge=0.0, le=1.0, description="Replaces epsilon; null = keep.", json_schema_extra=CLAMPS
    )
    rationale: str = Field("", max_length=120)


class Lookahead(Answer):
    """Try the executor's action on a copy of the game before taking it, while ``when`` holds.

    Each such step the agent plays ``horizon`` steps on a copy of the emulator (sticky actions
    off; the real game, its random generator included, is left as it was): the executor's action
    for ``hold`` steps, then ``idle_action``. If that keeps every life, the executor's action is
    taken. Otherwise the agent tries, in order, each plan "``idle_action`` for ``w`` steps, then a
    probe action for ``hold`` steps, then ``idle_action``" (each of ``probe_actions``, ``w`` = 0
    .. ``max_wait``) and last "``idle_action`` throughout"; of those that keep every life it takes
    the first step of the one with the most game score over the horizon (the earliest on a
    tie). When none keeps every life, the executor's action is taken. A copy exists only where
    the service runs the game itself (Atari); elsewhere, a client-side session say, the decision
    records ``no_copy`` and the executor's action stands.
    """

    when: list[Condition] = Field(min_length=1, max_length=MAX_CONDITIONS)
    horizon: int = Field(
        16,
        ge=1,
        le=MAX_LOOKAHEAD_HORIZON,
        description="Steps played ahead.",
        json_schema_extra=CLAMPS,
    )
    probe_actions: list[Name] = Field(min_length=1, max_length=MAX_PROBE_ACTIONS)
    idle_action: Name = Field("NOOP", description="The action between and after probes.")
    hold: int = Field(
        3,
        ge=1,
        le=MAX_PROBE_HOLD,
        description="Steps a probe action is held.",
        json_schema_extra=CLAMPS,
    )
    max_wait: int = Field(
        4,
        ge=0,
        le=MAX_PROBE_WAIT,
        description="Longest wait before a probe.",
        json_schema_extra=CLAMPS,
    )
    rationale: str = Field("", max_length=120)


class Strategy(Answer):
    """Direction for the executor over the next ``horizon`` steps.

    Each step the executor scores action ``a`` as

        q'[a] = q[a] + beta * bias[a] * (max(q) - min(q) + 1e-6 * (1 + |max(q)|))

    (``beta`` = 1 unless the executor is built otherwise), so a bias of +1 lifts an action
    above every unbiased one whatever the scale of Q, and a small bias only breaks near-ties;
    then masks to ``allowed_actions`` (q' = -inf elsewhere) and acts epsilon-greedily with
    ``epsilon`` when given (random actions drawn only among the allowed ones).

    ``rules`` make the direction conditional at step rate: every step, the first rule all of
    whose conditions hold on the describer's features supplies ``action_bias``,
    ``allowed_actions`` and ``epsilon`` (each of its null fields keeps the strategy's own);
    when no rule holds, the strategy's own fields apply.

    ``lookahead`` then may replace the action so chosen, on the steps where its own conditions
    hold and the game can be copied (see :class:`Lookahead`).
    """

    skill: Name | None = Field(None, description="Executor model to act; null = the default.")
    action_bias: ActionBias = Field(
        default_factory=dict,
        max_length=32,
        description="Action name -> bias in [-1, 1], in units of this step's Q range "
        "(max q - min q): +1 makes the action at least tie the best one.",
    )
    allowed_actions: list[Name] | None = Field(
        None, min_length=1, max_length=32, description="Only these actions may be taken."
    )
    epsilon: float | None = Field(
        None, ge=0.0, le=1.0, description="Exploration override.", json_schema_extra=CLAMPS
    )
    rules: list[StrategyRule] = Field(
        default_factory=list,
        max_length=MAX_RULES,
        description="Conditional overrides checked every step in order; the first whose "
        "conditions all hold applies.",
    )
    lookahead: Lookahead | None = Field(
        None, description="Check actions on a copy of the game while its conditions hold."
    )
    horizon: int = Field(
        100,
        ge=1,
        le=100_000,
        description="Steps this strategy is meant for.",
        json_schema_extra=CLAMPS,
    )
    rationale: str = Field("", max_length=280, description="Why, in one or two sentences.")

    def problems(
        self,
        action_names: list[str],
        skills: list[str] | None = None,
        features: list[str] | None = None,
    ) -> list[str]:
        """Names this strategy uses that the environment or the skill registry doesn't know.

        ``features`` None = the caller cannot tell which features exist: rule features are not
        checked (the executor treats an unreported feature as a false condition).
        """
        known = set(action_names)
        out = _action_problems("", self.action_bias, self.allowed_actions, known)
        for i, rule in enumerate(self.rules):
            where = f"rules[{i}]."
            out += _action_problems(where, rule.action_bias or {}, rule.allowed_actions, known)
            out += _feature_problems(f"{where}when", rule.when, features)
        if self.lookahead is not None:
            look = self.lookahead
            out += [
                f"lookahead.{field}: unknown action {a!r}"
                for field, names in (
                    ("probe_actions", look.probe_actions),
                    ("idle_action", [look.idle_action]),
                )
                for a in names
                if a not in known
            ]
            out += _feature_problems("lookahead.when", look.when, features)
        if self.skill is not None and self.skill not in (skills or []):
            out.append(f"skill: unknown skill {self.skill!r}")
        return out


def _action_problems(
    where: str, bias: dict[str, float], allowed: list[str] | None, known: set[str]
) -> list[str]:
    out = [f"{where}action_bias: unknown action {a!r}" for a in bias if a not in known]
    out += [
        f"{where}allowed_actions: unknown action {a!r}" for a in allowed or [] if a not in known
    ]
    return out


def _feature_problems(
    where: str, conditions: list[Condition], features: list[str] | None
) -> list[str]:
    if features is None:
        return []
    return [
        f"{where}[{j}].feature: unknown feature {c.feature!r}"
        for j, c in enumerate(conditions)
        if c.feature not in features
    ]
