"""A failure analysis: measured findings with evidence, structured suggestions, a narrative."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from hybrid_agent.contracts.base import Answer, Name, ShortText
from hybrid_agent.contracts.curriculum import Curriculum
from hybrid_agent.contracts.reward import RewardSpec
from hybrid_agent.contracts.strategy import Strategy

FindingKind = Literal[
    "action_collapse",
    "early_death",
    "reward_drought",
    "loop",
    "q_overestimation",
    "planner_fallback",
    "strategy_no_effect",
    "below_baseline",
    "other",
]
Severity = Literal["info", "warning", "critical"]


class Evidence(Answer):
    step_start: int | None = Field(None, ge=0)
    step_end: int | None = Field(None, ge=0)
    episode_id: str | None = Field(None, max_length=64)
    metrics: dict[Name, float] = Field(default_factory=dict, max_length=32)
    note: ShortText = ""


class Finding(Answer):
    kind: FindingKind
    severity: Severity = "warning"
    summary: str = Field(max_length=300)
    evidence: list[Evidence] = Field(default_factory=list, max_length=20)


SuggestionTarget = Literal["reward_spec", "hyperparameters", "curriculum", "strategy"]


class Suggestion(Answer):
    """A structured change a training job accepts as is; exactly the field for ``target``."""

    target: SuggestionTarget
    rationale: str = Field(max_length=500)
    reward_spec: RewardSpec | None = None
    hyperparameters: dict[Name, bool | int | float] | None = Field(None, max_length=16)
    curriculum: Curriculum | None = None
    strategy: Strategy | None = None

    @model_validator(mode="after")
    def _one_payload(self) -> Suggestion:
        payloads = {
            "reward_spec": self.reward_spec,
            "hyperparameters": self.hyperparameters,
            "curriculum": self.curriculum,
            "strategy": self.strategy,
        }
        given = [k for k, v in payloads.items() if v is not None]
        if given != [self.target]:
            raise ValueError(f"target {self.target!r} needs exactly the field {self.target!r}")
        return self


class Analysis(Answer):
    findings: list[Finding] = Field(default_factory=list, max_length=50)
    suggestions: list[Suggestion] = Field(default_factory=list, max_length=10)
    narrative: str = Field("", max_length=4000)
