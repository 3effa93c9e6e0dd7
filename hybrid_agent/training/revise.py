"""Between curriculum stages: a failure analysis of the last stage, and the planner's revision.

The trainee plays a few greedy episodes under the finished stage's overrides; the analysis
detectors digest them; the planner answers with an :class:`~hybrid_agent.contracts.Analysis`
whose suggestions are structured data. :func:`apply_suggestions` applies the ones a running job
can take — a new list of remaining stages, a reward spec for the next stage, an exploration
floor — after the same env checks a submitted spec gets, and records why it skipped the rest.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hybrid_agent.contracts import (
    Analysis,
    CurriculumStage,
    EpisodeRecord,
    Planner,
    PlannerCall,
    RewardSpec,
    Suggestion,
)
from hybrid_agent.training.curriculum import Revision, Trainee
from hybrid_agent.training.spec import curriculum_problems, describe, reward_problems

# Hyperparameter suggestions that map onto a stage: the end of the epsilon schedule becomes the
# next stage's exploration floor. Others (network, target sync...) can't change mid-job.
EPSILON_KEYS = ("exploration_final_eps",)
DIGEST_EPISODES = 2


def apply_suggestions(
    analysis: Analysis,
    remaining: list[CurriculumStage],
    *,
    env_id: str,
    taken: set[str],
    min_epsilon: float = 0.0,
) -> tuple[list[CurriculumStage], list[dict[str, Any]], list[dict[str, Any]]]:
    """``remaining`` with the usable suggestions applied; and what was applied / skipped, why.

    ``taken`` are the names of stages already run (a new stage may not reuse them).
    ``min_epsilon`` is the lowest epsilon the learner's own schedule ever reaches (its final
    epsilon; 0 under Boltzmann): an exploration floor at or below it would change nothing, so
    such a suggestion is skipped as a no-op rather than recorded as applied.
    """
    stages = list(remaining)
    applied: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    # Reward specs suggested by this analysis: each replaces the next stage's own, and
    # together they add up (a nudge charge and a life penalty for two findings of one run).
    suggested: RewardSpec | None = None

    def skip(s: Suggestion, why: str) -> None:
        skipped.append({"target": s.target, "rationale": s.rationale, "reason": why})

    for s in analysis.suggestions:
        if s.target == "curriculum" and s.curriculum is not None:
            problems = curriculum_problems(s.curriculum, env_id)
            reused = sorted(taken & {st.name for st in s.curriculum.stages})
            if problems or reused:
                skip(s, describe(problems) or f"stage names already used: {reused}")
                continue
            stages = list(s.curriculum.stages)
        elif s.target == "reward_spec" and s.reward_spec is not None:
            problems = reward_problems(("reward_spec",), s.reward_spec, env_id)
            if problems:
                skip(s, describe(problems))
                continue
            try:
                spec = s.reward_spec if suggested is None else suggested.combined(s.reward_spec)
            except ValueError as e:  # more terms than a spec may hold
                skip(s, f"can't add its terms to the suggested ones: {e}")
                continue
            suggested = spec
            stages[0] = stages[0].model_copy(update={"reward": spec})
        elif s.target == "hyperparameters" and s.hyperparameters:
            floor = next(
                (s.hyperparameters[k] for k in EPSILON_KEYS if k in s.hyperparameters), None
            )
            if not isinstance(floor, float | int) or isinstance(floor, bool):
                skip(s, f"can't change {sorted(s.hyperparameters)} in a running job")
                continue
            current = max(min_epsilon, stages[0].epsilon or 0.0)
            epsilon = min(1.0, float(floor))
            if epsilon <= current:
                skip(s, f"no change: exploration never goes below {current:g} in that stage")
                continue
            stages[0] = stages[0].model_copy(update={"epsilon": epsilon})
        else:
            skip(s, f"{s.target} suggestions don't apply to training")
            continue
        applied.append({"target": s.target, "rationale": s.rationale})
    return stages, applied, skipped


class PlannerReviser:
    """The :class:`~hybrid_agent.training.curriculum.Reviser` that asks a planner.

    ``record(stage, n_episodes, seed)`` plays greedy episodes under the stage's overrides.
    """

    def __init__(
        self,
        *,
        planner: Planner,
        env_id: str,
        record: Callable[[CurriculumStage, int, int], list[EpisodeRecord]],
        on_call: Callable[[PlannerCall], None],
        seed: int = 0,
        min_epsilon: float = 0.0,
    ) -> None:
        self.planner = planner
        self.env_id = env_id
        self.record = record
        self.on_call = on_call
        self.seed = seed
        self.min_epsilon = min_epsilon  # see apply_suggestions

    def revise(
        self,
        *,
        trainee: Trainee,
        done: list[CurriculumStage],
        remaining: list[CurriculumStage],
    ) -> Revision:
        from hybrid_agent.analysis.digest import digest

        finished = done[-1]
        summary = digest(self.record(finished, DIGEST_EPISODES, self.seed))
        planned = self.planner.analyze(summary)
        self.on_call(planned.call)
        stages, applied, skipped = apply_suggestions(
            planned.value,
            remaining,
            env_id=self.env_id,
            taken={s.name for s in done},
            min_epsilon=self.min_epsilon,
        )
        return Revision(
            stages=stages,
            record={
                "finished": finished.name,
                "findings": [
                    {"kind": f.kind, "severity": f.severity, "summary": f.summary}
                    for f in planned.value.findings
                ],
                "applied": applied,
                "skipped": skipped,
                "narrative": planned.value.narrative[:1000],
                "mean_raw_return": summary.mean_raw_return,
            },
        )
