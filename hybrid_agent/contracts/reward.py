"""Reward shaping: a sum of whitelisted, weighted signals (applied by ``envs/shaping.py``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from hybrid_agent.contracts.base import CLAMPS, Answer, Name

MAX_REWARD_WEIGHT = 1000.0

RewardSignal = Literal["env_reward", "life_lost", "step", "action", "terminal", "potential"]


class RewardTerm(Answer):
    """One whitelisted reward signal with a bounded weight.

    - ``env_reward``: scales the game's reward (weights of several such terms add up; without
      any ``env_reward`` term the game's reward is kept at scale 1).
    - ``life_lost``: added on each step where a life is lost.
    - ``step``: added on every step (negative = hurry, positive = survive).
    - ``action``: added whenever ``action`` is taken.
    - ``terminal``: added when the episode terminates (not on truncation).
    - ``potential``: ``weight * (gamma * phi(s') - phi(s))`` with ``phi`` the describer
      ``feature``; policy-invariant shaping.
    """

    signal: RewardSignal
    weight: float = Field(ge=-MAX_REWARD_WEIGHT, le=MAX_REWARD_WEIGHT)
    action: Name | None = Field(None, description="Action name, for signal == 'action'.")
    feature: Name | None = Field(None, description="Describer feature, for signal == 'potential'.")

    @model_validator(mode="after")
    def _operands(self) -> RewardTerm:
        if (self.signal == "action") != (self.action is not None):
            raise ValueError("`action` is required for signal 'action' and only for it")
        if (self.signal == "potential") != (self.feature is not None):
            raise ValueError("`feature` is required for signal 'potential' and only for it")
        return self


class RewardSpec(Answer):
    """A reward-shaping recipe: a sum of whitelisted terms, optionally clipped."""

    terms: list[RewardTerm] = Field(default_factory=list, max_length=16)
    clip: float | None = Field(
        None, gt=0, le=MAX_REWARD_WEIGHT, description="Clip the shaped reward to [-clip, clip]."
    )
    gamma: float = Field(
        0.99,
        ge=0.0,
        le=1.0,
        description="Discount of the potential terms.",
        json_schema_extra=CLAMPS,
    )
    rationale: str = Field("", max_length=280)

    def combined(self, other: RewardSpec) -> RewardSpec:
        """Both specs' terms in one (a term of ``other`` on a signal/action/feature this spec
        already has is left out: the first spec's weight holds), the tighter clip, this
        spec's gamma. Raises ValueError past 16 terms."""

        def key(t: RewardTerm) -> tuple[str, str | None, str | None]:
            return (t.signal, t.action, t.feature)

        have = {key(t) for t in self.terms}
        terms = [*self.terms, *(t for t in other.terms if key(t) not in have)]
        clips = [c for c in (self.clip, other.clip) if c is not None]
        rationale = "; ".join(r for r in (self.rationale, other.rationale) if r)
        return RewardSpec(
            terms=terms,
            clip=min(clips) if clips else None,
            gamma=self.gamma,
            rationale=rationale[:280],
        )

    def problems(self, action_names: list[str], features: list[str]) -> list[str]:
        """Action or feature names that this environment doesn't have."""
        out = []
        for i, t in enumerate(self.terms):
            if t.action is not None and t.action not in action_names:
                out.append(f"terms[{i}].action: unknown action {t.action!r}")
            if t.feature is not None and t.feature not in features:
                out.append(f"terms[{i}].feature: unknown feature {t.feature!r}")
        return out
