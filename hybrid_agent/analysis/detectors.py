"""Failure detectors: pure functions from episode records to measured findings.

Each ``detect_*`` function looks at one :class:`EpisodeRecord` and returns a list of
:class:`Finding` (empty when the episode does not show that failure), every finding carrying the
step ranges and numbers that support it. :func:`run_detectors` runs them all over a set of
episodes and merges findings of the same kind, so a digest of many episodes stays within the
schema's bounds. Thresholds live in :class:`Thresholds` so a caller can tune them in one place.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from hybrid_agent.contracts import EpisodeRecord, Evidence, Finding, Severity, Strategy

MAX_EVIDENCE = 20  # Finding.evidence bound in the schema


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """When each detector fires. Steps are agent steps (after frame skip)."""

    # action collapse: normalised entropy H(actions) / log(n_actions) below this
    collapse_entropy_ratio: float = 0.35
    collapse_critical_share: float = 0.95  # one action this often -> critical
    # an unused action is only evidence once the episode is long enough to have tried it
    unused_min_steps_per_action: int = 20
    # early death: a life lost within this many steps of its start (episode start or last loss)
    early_death_steps: int = 150
    early_death_critical_fraction: float = 0.5
    # reward drought: longest stretch of zero raw reward, as a fraction of the episode ...
    drought_fraction: float = 0.5
    drought_min_steps: int = 50
    # ... or this long whatever the episode's length: a Video Pinball ball cradled on a held
    # flipper scores nothing for thousands of steps, yet in a long game that is under half of it
    drought_long_steps: int = 1000
    # loops: observation hashes repeating with a period up to this, for at least min steps
    loop_max_period: int = 32
    loop_min_steps: int = 30
    loop_critical_fraction: float = 0.25
    # Q over-estimation against the realised discounted (shaped) return
    gamma: float = 0.99
    q_over_abs: float = 1.0  # mean gap must exceed this absolute amount ...
    q_over_rel: float = 0.5  # ... and this fraction of the mean |return|
    q_over_critical_ratio: float = 2.0
    q_min_steps: int = 20
    # planner fallbacks: any fallback is a warning, this share of calls is critical
    fallback_critical_share: float = 0.5
    # strategy with no visible effect: compare favoured-action share after vs before a change
    effect_window: int = 100
    effect_min_window: int = 5  # a flipper strategy may last only a few steps
    effect_min_shift: float = 0.1
    effect_saturated_share: float = 0.9  # already this share before: nothing left to shift
    effect_ineffective_fraction: float = 0.5
    # below baseline: a gap of this many standard errors is significant
    baseline_z: float = 2.0


DEFAULT_THRESHOLDS = Thresholds()

Detector = Callable[[EpisodeRecord, str | None, Thresholds], list[Finding]]


# --------------------------------------------------------------------------- helpers


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(start, end_exclusive)`` of each run of True in a 1-D boolean array."""
    padded = np.concatenate(([0], mask.astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(padded))
    return [(int(s), int(e)) for s, e in zip(edges[::2], edges[1::2], strict=True)]


def action_labels(record: EpisodeRecord) -> list[str]:
    """The record's action names, or the indices as names when it has none."""
    if record.action_names:
        return list(record.action_names)
    n = int(record.steps["actions"].max()) + 1 if record.length else 0
    return [str(i) for i in range(n)]


def action_counts(record: EpisodeRecord, n: int) -> np.ndarray:
    return np.bincount(record.steps["actions"].astype(np.int64), minlength=n)[:n]


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = r_t + gamma * G_{t+1}``, with ``G = 0`` after the last step."""
    out = np.empty(len(rewards), dtype=np.float64)
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = float(rewards[t]) + gamma * g
        out[t] = g
    return out


def _ev(
    episode_id: str | None, start: int | None, end: int | None, note: str = "", **metrics: float
) -> Evidence:
    return Evidence(
        episode_id=episode_id,
        step_start=start,
        step_end=end,
        # rounded for readable reports; a non-finite number (a ratio to 0) is left out
        metrics={k: round(float(v), 4) for k, v in metrics.items() if math.isfinite(v)},
        note=note[:500],
    )


TILT_FEATURE = "tilted"  # a describer feature that is 1 while the table is tilted (pinball)


def tilted_share(record: EpisodeRecord, start: int = 0, end: int | None = None) -> float | None:
    """Share of steps ``[start, end)`` with the table tilted; None without a tilt feature."""
    values = record.features.get(TILT_FEATURE)
    if values is None or len(values) == 0:
        return None
    window = values[start:end]
    return float(np.mean(window >= 0.5)) if len(window) else None


def _tilt_text(share: float | None) -> str:
    return "" if share is None else f"; the table was tilted on {share:.0%} of them"


# --------------------------------------------------------------------------- detectors


def detect_action_collapse(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Low entropy of the action distribution, or actions never used in a long enough episode."""
    names = action_labels(record)
    n, steps = len(names), record.length
    if n < 2 or steps == 0:
        return []
    counts = action_counts(record, n)
    p = counts / steps
    nz = p[p > 0]
    ratio = float(-(nz * np.log(nz)).sum() / math.log(n))
    top = int(counts.argmax())
    unused = [names[i] for i in np.flatnonzero(counts == 0)]
    long_enough = steps >= th.unused_min_steps_per_action * n
    collapsed = ratio < th.collapse_entropy_ratio
    if not collapsed and not (unused and long_enough):
        return []
    severity: Severity = "critical" if p[top] >= th.collapse_critical_share else "warning"
    tilt = tilted_share(record)
    if collapsed:
        summary = (
            f"Actions collapsed: entropy is {ratio:.0%} of the maximum; "
            f"{names[top]} takes {p[top]:.0%} of {steps} steps{_tilt_text(tilt)}."
        )
    else:
        severity = "info"
        summary = f"{len(unused)} of {n} actions never used in {steps} steps: {', '.join(unused)}."
    note = f"top action {names[top]}" + (f"; never used: {', '.join(unused)}" if unused else "")
    extra = {"tilted_share": tilt} if tilt is not None else {}
    ev = _ev(
        episode_id,
        0,
        steps - 1,
        note,
        entropy_ratio=ratio,
        top_action_share=float(p[top]),
        unused_actions=len(unused),
        **extra,
    )
    return [Finding(kind="action_collapse", severity=severity, summary=summary, evidence=[ev])]


def life_spans(record: EpisodeRecord) -> list[tuple[int, int]]:
    """``(first_step, step_of_loss)`` of each life that ended in a loss."""
    lives = record.steps["lives"].astype(np.int64)
    if len(lives) < 2 or lives.min() < 0:
        return []
    lost = np.flatnonzero(np.diff(lives) < 0) + 1  # steps at which a life was lost
    starts = np.concatenate(([0], lost + 1))[: len(lost)]
    return [(int(s), int(e)) for s, e in zip(starts, lost, strict=True)]


def detect_early_death(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Lives lost within ``early_death_steps`` of the life's start (the launch)."""
    spans = life_spans(record)
    early = [(s, e) for s, e in spans if e - s + 1 <= th.early_death_steps]
    if not early:
        return []
    fraction = len(early) / len(spans)
    severity: Severity = "critical" if fraction >= th.early_death_critical_fraction else "warning"
    summary = (
        f"{len(early)} of {len(spans)} lives lost within {th.early_death_steps} steps "
        f"of their start (shortest {min(e - s + 1 for s, e in early)} steps)."
    )
    evidence = [
        _ev(episode_id, s, e, "life lost soon after start", life_steps=e - s + 1) for s, e in early
    ]
    return [
        Finding(
            kind="early_death", severity=severity, summary=summary, evidence=evidence[:MAX_EVIDENCE]
        )
    ]


def detect_reward_drought(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """The longest stretch of zero raw reward, when it is a large part of the episode or long
    in itself (``drought_long_steps``)."""
    steps = record.length
    stretches = runs(record.steps["rewards"] == 0)
    if not stretches:
        return []
    start, end = max(stretches, key=lambda r: r[1] - r[0])
    length = end - start
    fraction = length / steps
    if length < th.drought_min_steps or (
        fraction < th.drought_fraction and length < th.drought_long_steps
    ):
        return []
    severity: Severity = "critical" if length == steps else "warning"
    names = action_labels(record)
    counts = np.bincount(record.steps["actions"][start:end].astype(np.int64), minlength=len(names))
    top = int(counts.argmax())
    top_share = float(counts[top] / length)
    tilt = tilted_share(record, start, end)
    summary = (
        f"No reward for {length} consecutive steps ({fraction:.0%} of the episode), "
        f"steps {start}-{end - 1}; {names[top]} took {top_share:.0%} of them{_tilt_text(tilt)}."
    )
    extra = {"tilted_share": tilt} if tilt is not None else {}
    ev = _ev(
        episode_id,
        start,
        end - 1,
        f"top action {names[top]}",
        drought_steps=length,
        drought_fraction=fraction,
        top_action_share=top_share,
        **extra,
    )
    return [Finding(kind="reward_drought", severity=severity, summary=summary, evidence=[ev])]


def detect_loops(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Stretches where the observation hash repeats with a short period (a stuck or cycling agent).

    A stretch of period ``p`` is a run of steps with ``hash[t] == hash[t - p]``; only the longest
    stretch per period is kept, and the longest overall is the headline.
    """
    h = record.steps["obs_hash"]
    if len(h) == 0 or not h.any():  # all-zero hashes: the loop did not record them
        return []
    found: list[tuple[int, int, int]] = []  # (start, end_exclusive, period)
    for p in range(1, min(th.loop_max_period, len(h) - 1) + 1):
        shortest = max(th.loop_min_steps, 2 * p)
        for s, e in runs(h[p:] == h[:-p]):
            start, end = s, e + p  # the run covers steps s .. e-1+p
            if end - start >= shortest and not _explained(found, start, end, p):
                found.append((start, end, p))
    if not found:
        return []
    covered = np.zeros(len(h), dtype=bool)
    for s, e, _ in found:
        covered[s:e] = True
    fraction = float(covered.mean())
    found.sort(key=lambda r: (r[0] - r[1], r[2]))  # longest first, then shortest period
    start, end, period = found[0]
    severity: Severity = "critical" if fraction >= th.loop_critical_fraction else "warning"
    summary = (
        f"Observations repeat with period {period} for {end - start} steps "
        f"(steps {start}-{end - 1}); {fraction:.0%} of the episode is in such loops."
    )
    evidence = [
        _ev(episode_id, s, e - 1, "", period=p, loop_steps=e - s, loop_fraction=fraction)
        for s, e, p in found[:MAX_EVIDENCE]
    ]
    return [Finding(kind="loop", severity=severity, summary=summary, evidence=evidence)]


def _explained(found: list[tuple[int, int, int]], start: int, end: int, period: int) -> bool:
    """Whether a loop with a period dividing ``period`` covers most of ``start..end``.

    A cycle of period 2 also repeats with period 4, 6, ...; those are the same loop.
    """
    for s, e, p in found:
        if period % p == 0 and min(e, end) - max(s, start) >= 0.9 * (end - start):
            return True
    return False


def detect_q_overestimation(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """``q_taken`` against the realised discounted shaped return (what Q was trained to predict).

    After a truncation the tail of the return is unknown, so the last steps (where ``gamma**k``
    still weighs more than 5%) are left out for truncated episodes.
    """
    q = record.steps["q_taken"].astype(np.float64)
    g = discounted_returns(record.steps["shaped_rewards"], th.gamma)
    usable = len(q)
    if record.truncated and th.gamma < 1:
        usable -= math.ceil(math.log(0.05) / math.log(th.gamma))
    keep = np.isfinite(q[: max(usable, 0)])
    if keep.sum() < th.q_min_steps:
        return []
    q, g = q[: max(usable, 0)][keep], g[: max(usable, 0)][keep]
    mean_q, mean_g = float(q.mean()), float(g.mean())
    gap = mean_q - mean_g
    scale = float(np.abs(g).mean())
    if gap <= max(th.q_over_abs, th.q_over_rel * scale):
        return []
    ratio = mean_q / mean_g if abs(mean_g) > 1e-9 else math.inf
    severity: Severity = (
        "critical" if not math.isfinite(ratio) or ratio >= th.q_over_critical_ratio else "warning"
    )
    ratio_text = f"{ratio:.1f}x" if math.isfinite(ratio) else "far above"
    summary = (
        f"Q over-estimates: mean Q of the taken action {mean_q:.2f} vs realised discounted "
        f"return {mean_g:.2f} ({ratio_text}, gamma {th.gamma})."
    )
    ev = _ev(
        episode_id,
        0,
        usable - 1,
        "",
        mean_q_taken=mean_q,
        mean_return=mean_g,
        mean_gap=gap,
        ratio=ratio,
        steps=int(keep.sum()),
    )
    return [Finding(kind="q_overestimation", severity=severity, summary=summary, evidence=[ev])]


def detect_planner_fallbacks(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Planner calls that fell back to the rules planner (timeouts, budget, invalid replies)."""
    calls = record.planner_calls
    fallbacks = [c for c in calls if c.outcome == "fallback"]
    if not fallbacks:
        return []
    reasons = Counter((c.fallback_reason or "unknown").split(":")[0] for c in fallbacks)
    timeouts = sum(n for r, n in reasons.items() if "timeout" in r.lower())
    share = len(fallbacks) / len(calls)
    severity: Severity = "critical" if share >= th.fallback_critical_share else "warning"
    reason_text = ", ".join(f"{r} x{n}" for r, n in reasons.most_common())
    summary = (
        f"{len(fallbacks)} of {len(calls)} planner calls fell back to rules "
        f"({timeouts} timeouts): {reason_text}."
    )[:300]
    steps = [c.requested_at_step for c in fallbacks if c.requested_at_step is not None]
    ev = _ev(
        episode_id,
        min(steps) if steps else None,
        max(steps) if steps else None,
        reason_text,
        calls=len(calls),
        fallbacks=len(fallbacks),
        timeouts=timeouts,
        repaired=sum(c.outcome == "repaired" for c in calls),
        mean_latency_ms=float(np.mean([c.latency_ms for c in calls])),
    )
    return [Finding(kind="planner_fallback", severity=severity, summary=summary, evidence=[ev])]


def favoured_actions(strategy: Strategy, names: Sequence[str]) -> set[int] | None:
    """Indices a strategy pushes toward, or None when it does not direct actions at all."""
    index = {a: i for i, a in enumerate(names)}
    if strategy.allowed_actions is not None:
        allowed = {index[a] for a in strategy.allowed_actions if a in index}
        return allowed if 0 < len(allowed) < len(names) else None
    up = {index[a] for a, b in strategy.action_bias.items() if b > 0 and a in index}
    down = {index[a] for a, b in strategy.action_bias.items() if b < 0 and a in index}
    if up:
        return up
    return set(range(len(names))) - down if down else None


def detect_strategy_no_effect(
    record: EpisodeRecord, episode_id: str | None = None, th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Strategies whose favoured actions are not taken more after they took effect than before.

    The window after a change runs to the next change, its horizon or ``effect_window`` steps,
    whichever comes first. The comparison is the share of favoured actions in the preceding
    ``effect_window`` steps; at the episode start (nothing before) it is the uniform share.
    """
    names = action_labels(record)
    actions = record.steps["actions"]
    changes = sorted(record.strategies, key=lambda c: c.step)
    judged: list[Evidence] = []
    ineffective: list[Evidence] = []
    for i, change in enumerate(changes):
        favoured = favoured_actions(change.strategy, names)
        if favoured is None:
            continue
        nxt = changes[i + 1].step if i + 1 < len(changes) else record.length
        end = min(nxt, change.step + change.strategy.horizon, change.step + th.effect_window)
        after = actions[change.step : end]
        if len(after) < th.effect_min_window:
            continue
        before = actions[max(0, change.step - th.effect_window) : change.step]
        fav = np.isin(after, list(favoured))
        share_after = float(fav.mean())
        if len(before) >= th.effect_min_window:
            share_before = float(np.isin(before, list(favoured)).mean())
        else:
            share_before = len(favoured) / len(names)
        if min(share_before, share_after) >= th.effect_saturated_share:
            continue  # the executor already did what the strategy asks: nothing to show
        ev = _ev(
            episode_id,
            change.step,
            end - 1,
            f"favours {', '.join(names[j] for j in sorted(favoured))}; source {change.source}",
            share_before=share_before,
            share_after=share_after,
            shift=share_after - share_before,
        )
        judged.append(ev)
        if share_after - share_before < th.effect_min_shift:
            ineffective.append(ev)
    if not judged or len(ineffective) / len(judged) < th.effect_ineffective_fraction:
        return []
    summary = (
        f"{len(ineffective)} of {len(judged)} directive strategies changed the favoured-action "
        f"share by less than {th.effect_min_shift:.0%}."
    )
    return [
        Finding(
            kind="strategy_no_effect",
            severity="warning",
            summary=summary,
            evidence=ineffective[:MAX_EVIDENCE],
        )
    ]


DETECTORS: tuple[Detector, ...] = (
    detect_action_collapse,
    detect_early_death,
    detect_reward_drought,
    detect_loops,
    detect_q_overestimation,
    detect_planner_fallbacks,
    detect_strategy_no_effect,
)


def detect_below_baseline(
    returns: Sequence[float], baseline: Sequence[float], th: Thresholds = DEFAULT_THRESHOLDS
) -> list[Finding]:
    """Mean raw return below the baseline's, with the gap in standard errors (Welch)."""
    if not returns or not baseline:
        return []
    mean, base = float(np.mean(returns)), float(np.mean(baseline))
    if mean >= base:
        return []
    var = (np.var(returns, ddof=1) / len(returns) if len(returns) > 1 else 0.0) + (
        np.var(baseline, ddof=1) / len(baseline) if len(baseline) > 1 else 0.0
    )
    z = (mean - base) / math.sqrt(var) if var > 0 else -math.inf
    significant = z <= -th.baseline_z
    severity: Severity = "warning" if significant else "info"
    z_text = f"{z:.1f}" if math.isfinite(z) else "-inf"
    summary = (
        f"Mean raw return {mean:.1f} over {len(returns)} episodes is below the baseline's "
        f"{base:.1f} over {len(baseline)} (z = {z_text}; "
        f"{'significant' if significant else 'not significant'} at {th.baseline_z:.0f} SE)."
    )
    ev = _ev(
        None,
        None,
        None,
        "",
        mean_return=mean,
        baseline_mean_return=base,
        gap=mean - base,
        z=z,
        episodes=len(returns),
        baseline_episodes=len(baseline),
    )
    return [Finding(kind="below_baseline", severity=severity, summary=summary, evidence=[ev])]


_SEVERITY_RANK: dict[Severity, int] = {"info": 0, "warning": 1, "critical": 2}


def merge_findings(per_episode: Sequence[list[Finding]], total: int) -> list[Finding]:
    """One finding per kind across episodes: the worst episode's summary, everyone's evidence."""
    by_kind: dict[str, list[Finding]] = {}
    for findings in per_episode:
        for f in findings:
            by_kind.setdefault(f.kind, []).append(f)
    merged = []
    for group in by_kind.values():
        worst = max(group, key=lambda f: _SEVERITY_RANK[f.severity])
        if len(group) == 1 and total == 1:
            merged.append(worst)
            continue
        evidence = [e for f in group for e in f.evidence][:MAX_EVIDENCE]
        summary = f"{worst.summary} (in {len(group)} of {total} episodes)"[:300]
        merged.append(worst.model_copy(update={"summary": summary, "evidence": evidence}))
    return merged


def run_detectors(
    records: Sequence[EpisodeRecord],
    episode_ids: Sequence[str | None] | None = None,
    *,
    baseline_returns: Sequence[float] | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> list[Finding]:
    """All detectors over all episodes, merged per kind; most severe first, then detector order."""
    ids = list(episode_ids) if episode_ids is not None else [None] * len(records)
    if len(ids) != len(records):
        raise ValueError("episode_ids: need one id per record")
    per_episode = [
        [f for detector in DETECTORS for f in detector(r, i, thresholds)]
        for r, i in zip(records, ids, strict=True)
    ]
    findings = merge_findings(per_episode, len(records))
    if baseline_returns:
        returns = [r.raw_return for r in records]
        findings += detect_below_baseline(returns, baseline_returns, thresholds)
    return sorted(findings, key=lambda f: -_SEVERITY_RANK[f.severity])
