"""Digest one or more episode records into the compact :class:`EpisodeDigest` a planner reads."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybrid_agent.analysis.detectors import (
    DEFAULT_THRESHOLDS,
    Thresholds,
    action_counts,
    action_labels,
    run_detectors,
)
from hybrid_agent.contracts import EpisodeDigest, EpisodeRecord, FeatureStats

RECENT_REWARDS = 256  # EpisodeDigest.recent_rewards bound


def same_env(records: Sequence[EpisodeRecord], what: str) -> str:
    """The one env id the records share; ValueError naming ``what`` otherwise."""
    if not records:
        raise ValueError(f"{what}: at least one episode is needed")
    envs = sorted({r.env_id for r in records})
    if len(envs) > 1:
        raise ValueError(f"{what}: episodes come from different environments: {envs}")
    return envs[0]


def action_histogram(records: Sequence[EpisodeRecord]) -> dict[str, int]:
    """Action name -> times taken, over all records (names from the first record)."""
    names = action_labels(records[0])
    total = np.zeros(len(names), dtype=np.int64)
    for r in records:
        total += action_counts(r, len(names))
    return {name: int(c) for name, c in zip(names, total, strict=True)}


def feature_stats(records: Sequence[EpisodeRecord]) -> dict[str, FeatureStats]:
    """Mean, min and max of each describer feature over all steps (NaN steps left out)."""
    out = {}
    for name in records[0].features:
        values = np.concatenate([r.features[name] for r in records if name in r.features])
        values = values[np.isfinite(values)].astype(np.float64)
        if len(values):
            out[name] = FeatureStats(
                mean=float(values.mean()), min=float(values.min()), max=float(values.max())
            )
    return out


def digest(
    records: Sequence[EpisodeRecord],
    *,
    episode_ids: Sequence[str] | None = None,
    baseline: Sequence[EpisodeRecord] | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> EpisodeDigest:
    """Summarise ``records`` (same env) with the detectors' findings; compare with ``baseline``."""
    env_id = same_env(records, "episodes")
    baseline_returns = None
    if baseline:
        if same_env(baseline, "baseline") != env_id:
            raise ValueError(f"baseline: episodes are not from {env_id}")
        baseline_returns = [b.raw_return for b in baseline]
    skills = sorted({c.strategy.skill for r in records for c in r.strategies if c.strategy.skill})
    return EpisodeDigest(
        env_id=env_id,
        episode_ids=list(episode_ids or []),
        episodes=len(records),
        total_steps=sum(r.length for r in records),
        raw_returns=[r.raw_return for r in records],
        lengths=[r.length for r in records],
        lives_lost=sum(r.lives_lost for r in records),
        action_names=action_labels(records[0]),
        action_histogram=action_histogram(records),
        features=feature_stats(records),
        recent_rewards=[float(x) for x in records[-1].steps["rewards"][-RECENT_REWARDS:]],
        skills=skills,
        planner_fallbacks=sum(c.outcome == "fallback" for r in records for c in r.planner_calls),
        baseline_mean_return=float(np.mean(baseline_returns)) if baseline_returns else None,
        findings=run_detectors(
            records, episode_ids, baseline_returns=baseline_returns, thresholds=thresholds
        ),
    )
