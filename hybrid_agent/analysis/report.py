"""A failure-analysis report: measured digest, the planner's analysis, the call, the plots.

:func:`build_report` is the pure pipeline (records in, report out); the store and the HTTP API
persist and serve what it returns. The detectors' findings are the report's findings: they are
measured and carry evidence. The planner contributes the narrative and the suggestions, and any
finding of a kind the detectors did not report (validated data, like everything it answers).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from hybrid_agent.analysis.detectors import DEFAULT_THRESHOLDS, Thresholds
from hybrid_agent.analysis.digest import digest
from hybrid_agent.analysis.plots import report_plots
from hybrid_agent.contracts import (
    Analysis,
    EpisodeRecord,
    Evidence,
    Finding,
    Planner,
    Report,
    Suggestion,
)

MAX_FINDINGS = 50  # Analysis.findings bound


def combine(measured: Sequence[Finding], planned: Analysis) -> Analysis:
    """Measured findings first, then the planner's findings of kinds not measured."""
    kinds = {f.kind for f in measured}
    extra = [f for f in planned.findings if f.kind not in kinds]
    findings = [*measured, *extra][:MAX_FINDINGS]
    return planned.model_copy(update={"findings": findings})


def build_report(
    records: Sequence[EpisodeRecord],
    *,
    planner: Planner,
    episode_ids: Sequence[str] | None = None,
    baseline: Sequence[EpisodeRecord] | None = None,
    baseline_ids: Sequence[str] | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
    with_plots: bool = True,
) -> Report:
    """Digest ``records``, ask ``planner`` to analyse the digest, draw the plots."""
    d = digest(records, episode_ids=episode_ids, baseline=baseline, thresholds=thresholds)
    planned = planner.analyze(d)
    plots = (
        report_plots(records, episode_ids, baseline=baseline, gamma=thresholds.gamma)
        if with_plots
        else []
    )
    return Report(
        analysis=combine(d.findings, planned.value),
        digest=d,
        planner_call=planned.call,
        plots=plots,
        baseline_episode_ids=list(baseline_ids or []),
    )


# --------------------------------------------------------------------------- shared by renderers


def _num(x: float) -> str:
    return f"{x:,.1f}" if abs(x) >= 100 or x != int(x) else f"{int(x):,}"


def overview_rows(report: Report) -> list[tuple[str, str]]:
    """The report's headline numbers as (label, plain text) pairs."""
    d, call = report.digest, report.planner_call
    mean = d.mean_raw_return
    rows = [
        ("environment", d.env_id),
        ("episodes", f"{d.episodes}" + (f" ({', '.join(d.episode_ids)})" if d.episode_ids else "")),
        ("steps", f"{d.total_steps:,} (lengths {', '.join(f'{n:,}' for n in d.lengths[:10])})"),
        ("mean raw return", _num(mean) if mean is not None else "n/a"),
    ]
    if d.baseline_mean_return is not None:
        base = f"{_num(d.baseline_mean_return)}"
        if report.baseline_episode_ids:
            base += f" ({len(report.baseline_episode_ids)} episodes)"
        rows.append(("baseline mean return", base))
    rows += [
        ("lives lost", f"{d.lives_lost}"),
        ("planner fallbacks during the episodes", f"{d.planner_fallbacks}"),
        (
            "analysis by",
            f"{call.backend}"
            + (f" ({call.model})" if call.model else "")
            + f", {call.outcome}"
            + (f": {call.fallback_reason}" if call.fallback_reason else ""),
        ),
    ]
    return rows


def evidence_line(ev: Evidence) -> str:
    """One evidence item as plain text: where, the numbers, the note."""
    parts = []
    if ev.episode_id:
        parts.append(f"episode {ev.episode_id}")
    if ev.step_start is not None:
        end = f"-{ev.step_end}" if ev.step_end is not None and ev.step_end != ev.step_start else ""
        parts.append(f"steps {ev.step_start}{end}")
    if ev.metrics:
        parts.append(", ".join(f"{k} {v:g}" for k, v in ev.metrics.items()))
    if ev.note:
        parts.append(ev.note)
    return "; ".join(parts)


def suggestion_payload(s: Suggestion) -> dict[str, Any]:
    """The structured change of a suggestion, as a job spec takes it."""
    include: set[str] = {s.target}
    return s.model_dump(mode="json", include=include)
