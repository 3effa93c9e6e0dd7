"""A curriculum: ordered training stages, each with overrides, reward, exploration and a budget."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from hybrid_agent.contracts.base import CLAMPS, Answer, Name
from hybrid_agent.contracts.reward import RewardSpec

CurriculumMetric = Literal[
    "eval_mean_return", "train_mean_return", "eval_mean_length", "train_mean_length"
]
OverrideValue = bool | int | float | str


class AdvanceRule(Answer):
    """Advance when ``metric`` averaged over the last ``window`` measurements passes."""

    metric: CurriculumMetric = "eval_mean_return"
    op: Literal[">=", "<="] = ">="
    threshold: float = Field(ge=-1e9, le=1e9)
    window: int = Field(3, ge=1, le=100, json_schema_extra=CLAMPS)

    def holds(self, values: list[float]) -> bool:
        if len(values) < self.window:
            return False
        mean = sum(values[-self.window :]) / self.window
        return mean >= self.threshold if self.op == ">=" else mean <= self.threshold


class CurriculumStage(Answer):
    """One stage: env overrides (from the family's whitelist), reward, exploration, budget."""

    name: Name
    env_overrides: dict[Name, OverrideValue] = Field(default_factory=dict, max_length=16)
    reward: RewardSpec | None = None
    epsilon: float | None = Field(
        None,
        ge=0.0,
        le=1.0,
        description="Exploration floor for this stage; null = schedule.",
        json_schema_extra=CLAMPS,
    )
    budget_steps: int = Field(ge=100, le=50_000_000, json_schema_extra=CLAMPS)
    advance: AdvanceRule | None = Field(None, description="Null = run the whole budget.")


class Curriculum(Answer):
    """Ordered stages a training job runs through."""

    stages: list[CurriculumStage] = Field(min_length=1, max_length=12)
    rationale: str = Field("", max_length=500)

    @model_validator(mode="after")
    def _unique_names(self) -> Curriculum:
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError("stage names must be unique")
        return self
