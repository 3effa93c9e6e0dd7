"""Planner contracts and backends. Answers are data, validated and bounded; never code."""

from hybrid_agent.planner.cache import ReplyCache
from hybrid_agent.planner.checks import (
    analysis_problems,
    curriculum_problems,
    reward_problems,
    strategy_problems,
)
from hybrid_agent.planner.factory import PLANNER_KINDS, make_planner
from hybrid_agent.planner.llm import LLMPlanner
from hybrid_agent.planner.protocol import Planned, Planner, PlannerCall
from hybrid_agent.planner.rules import RulesPlanner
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
    "PLANNER_KINDS",
    "AdvanceRule",
    "Analysis",
    "Curriculum",
    "CurriculumStage",
    "EpisodeDigest",
    "Evidence",
    "FeatureStats",
    "Finding",
    "LLMPlanner",
    "Planned",
    "Planner",
    "PlannerCall",
    "PlanningContext",
    "ReplyCache",
    "RewardSpec",
    "RewardTerm",
    "RulesPlanner",
    "Strategy",
    "Suggestion",
    "TaskInfo",
    "analysis_problems",
    "curriculum_problems",
    "make_planner",
    "reward_problems",
    "strategy_problems",
]
