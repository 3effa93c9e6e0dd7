"""A strategy: direction for the executor over the next steps, optionally conditional per step."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from hybrid_agent.contracts.base import Answer, Name

ActionBias = dict[Name, Annotated[float, Field(ge=-1.0, le=1.0)]]
Comparison = Literal["<", "<=", ">", ">=", "==", "!="]
MAX_RULES = 8
MAX_CONDITIONS = 4
FEATURE_VALUE_BOUND = 1e9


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
        None, ge=0.0, le=1.0, description="Replaces epsilon; null = keep."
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
    epsilon: float | None = Field(None, ge=0.0, le=1.0, description="Exploration override.")
    rules: list[StrategyRule] = Field(
        default_factory=list,
        max_length=MAX_RULES,
        description="Conditional overrides checked every step in order; the first whose "
        "conditions all hold applies.",
    )
    horizon: int = Field(100, ge=1, le=100_000, description="Steps this strategy is meant for.")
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
            if features is not None:
                out += [
                    f"{where}when[{j}].feature: unknown feature {c.feature!r}"
                    for j, c in enumerate(rule.when)
                    if c.feature not in features
                ]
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
