"""What a planner is given: the planning context, the task, the digest of episodes."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from hybrid_agent.contracts.analysis import Finding
from hybrid_agent.contracts.base import Input
from hybrid_agent.contracts.strategy import Strategy

EnvFamily = Literal["atari", "classic_control"]
PlanningEvent = Literal["episode_start", "periodic", "life_lost"]

# Env steps a training run gets when nobody says (`TaskInfo.total_steps` None, or
# `hybrid-agent train` without --total-steps).
DEFAULT_TOTAL_STEPS: dict[EnvFamily, int] = {"atari": 1_000_000, "classic_control": 50_000}


class PlanningContext(Input):
    """What the planner sees when asked for a strategy."""

    env_id: str
    event: PlanningEvent = "periodic"
    step: int = Field(0, ge=0, description="Step of the episode at which the request was made.")
    features: dict[str, float] = Field(default_factory=dict)
    feature_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="(low, high) of features whose range is known."
    )
    lives: int | None = None
    recent_rewards: list[float] = Field(default_factory=list, max_length=256)
    recent_actions: dict[str, int] = Field(default_factory=dict, description="Action histogram.")
    action_names: list[str]
    skills: list[str] = Field(default_factory=list)
    current: Strategy | None = None
    executor_guided_by: str | None = Field(
        None,
        max_length=64,
        description="The planner whose strategies the executor was trained under, with the "
        "guide margin teaching it their actions (`rules`, `llm`); None: trained without one, "
        "untrained, or unknown. An executor that learned a planner's rules already follows "
        "them, so that planner may send them as tie-breakers (small biases) rather than orders.",
    )


class TaskInfo(Input):
    """What the planner sees when asked for reward shaping or a curriculum."""

    env_id: str
    family: EnvFamily
    action_names: list[str]
    features: list[str] = Field(default_factory=list, description="Describer feature names.")
    has_lives: bool = False
    total_steps: int | None = Field(None, ge=1)  # None: DEFAULT_TOTAL_STEPS[family]
    env_overrides: list[str] = Field(
        default_factory=list, description="Env override names a curriculum may use."
    )
    description: str = Field("", max_length=2000)


class FeatureStats(Input):
    mean: float
    min: float
    max: float


class EpisodeDigest(Input):
    """A compact summary of one or more episodes, for failure analysis."""

    env_id: str
    episode_ids: list[str] = Field(default_factory=list)
    episodes: int = Field(1, ge=1)
    total_steps: int = Field(0, ge=0)
    raw_returns: list[float] = Field(default_factory=list)
    lengths: list[int] = Field(default_factory=list)
    lives_lost: int = 0
    action_names: list[str]
    action_histogram: dict[str, int] = Field(default_factory=dict)
    features: dict[str, FeatureStats] = Field(default_factory=dict)
    recent_rewards: list[float] = Field(default_factory=list, max_length=256)
    skills: list[str] = Field(default_factory=list)
    planner_fallbacks: int = 0
    baseline_mean_return: float | None = None
    findings: list[Finding] = Field(
        default_factory=list, description="What the detectors measured; the planner narrates."
    )

    @property
    def mean_raw_return(self) -> float | None:
        return sum(self.raw_returns) / len(self.raw_returns) if self.raw_returns else None
