"""Planner contracts and backends. Answers are data, validated and bounded; never code."""

from hybrid_agent.planner.protocol import Planned, Planner, PlannerCall
from hybrid_agent.planner.schemas import (
    AdvanceRule,
    Analysis,
    Curriculum,
    CurriculumStage,
    EpisodeDigest,
    Evidence,
    FeatureStats,
    Finding,
    PlanningContext,
    RewardSpec,
    RewardTerm,
    Strategy,
    Suggestion,
    TaskInfo,
)

__all__ = [
    "AdvanceRule",
    "Analysis",
    "Curriculum",
    "CurriculumStage",
    "EpisodeDigest",
    "Evidence",
    "FeatureStats",
    "Finding",
    "Planned",
    "Planner",
    "PlannerCall",
    "PlanningContext",
    "RewardSpec",
    "RewardTerm",
    "Strategy",
    "Suggestion",
    "TaskInfo",
]
