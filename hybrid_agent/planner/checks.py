"""Checks of an answer against the input it answers: names the environment doesn't have.

Pydantic validates each answer on its own (types, bounds, shape); these functions add what only
the request knows — the environment's action and feature names, the skills in the registry, the
env overrides a curriculum may use, the step budget. Each returns human-readable problems (empty
= fine), phrased so that they can be sent back to an LLM as the reason for a re-ask.
"""

from __future__ import annotations

from hybrid_agent.contracts import (
    Analysis,
    Curriculum,
    EpisodeDigest,
    PlanningContext,
    RewardSpec,
    Strategy,
    TaskInfo,
)


def env_features(ctx: PlanningContext) -> list[str]:
    """The environment's feature names: those reported now and those its describer ranges.

    A client-side session may report fewer than its describer has; a rule may still name the
    others (their comparisons are false while unreported)."""
    return list(ctx.features) + [f for f in ctx.feature_ranges if f not in ctx.features]


def strategy_problems(strategy: Strategy, ctx: PlanningContext) -> list[str]:
    return strategy.problems(ctx.action_names, ctx.skills, env_features(ctx) or None)


def reward_problems(spec: RewardSpec, task: TaskInfo) -> list[str]:
    return spec.problems(task.action_names, task.features)


def curriculum_problems(curriculum: Curriculum, task: TaskInfo) -> list[str]:
    out = []
    allowed = set(task.env_overrides)
    for i, stage in enumerate(curriculum.stages):
        out += [
            f"stages[{i}].env_overrides: {name!r} is not an allowed override"
            f" (allowed: {', '.join(sorted(allowed)) or 'none'})"
            for name in stage.env_overrides
            if name not in allowed
        ]
        if stage.reward is not None:
            out += _prefixed(f"stages[{i}].reward", reward_problems(stage.reward, task))
    total = sum(stage.budget_steps for stage in curriculum.stages)
    if task.total_steps is not None and total > task.total_steps:
        out.append(f"stages: budgets add up to {total}, more than total_steps {task.total_steps}")
    return out


def analysis_problems(analysis: Analysis, digest: EpisodeDigest) -> list[str]:
    """Suggestions must name actions, features and skills of the analysed environment."""
    features = list(digest.features)
    out = []
    for i, s in enumerate(analysis.suggestions):
        where = f"suggestions[{i}]"
        if s.reward_spec is not None:
            out += _prefixed(
                f"{where}.reward_spec", s.reward_spec.problems(digest.action_names, features)
            )
        if s.strategy is not None:
            out += _prefixed(
                f"{where}.strategy",
                s.strategy.problems(digest.action_names, digest.skills, features or None),
            )
        for j, stage in enumerate(s.curriculum.stages if s.curriculum else []):
            if stage.reward is not None:
                out += _prefixed(
                    f"{where}.curriculum.stages[{j}].reward",
                    stage.reward.problems(digest.action_names, features),
                )
    return out


def _prefixed(prefix: str, problems: list[str]) -> list[str]:
    return [f"{prefix}.{p}" for p in problems]
