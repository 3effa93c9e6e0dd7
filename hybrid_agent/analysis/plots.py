"""Report plots as PNG bytes, drawn with matplotlib's Agg canvas.

Figures are built with the object API (``Figure`` + ``FigureCanvasAgg``), never ``pyplot``, so
there is no global figure state and plotting is safe from the web server's worker threads.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from hybrid_agent.analysis.detectors import discounted_returns
from hybrid_agent.analysis.digest import action_histogram
from hybrid_agent.contracts import EpisodeRecord, Plot

MAX_PLOTTED_EPISODES = 8  # more lines than this are unreadable
DPI = 100


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _labels(ids: Sequence[str | None], n: int) -> list[str]:
    """Legend labels: ids shortened to 8 characters (store ids are 32 hex digits)."""
    padded = [*list(ids)[:n], *[None] * max(0, n - len(ids))]
    return [i[:8] if i else f"episode {k + 1}" for k, i in enumerate(padded)]


def _finish(ax: Axes, xlabel: str, ylabel: str, legend: bool = True) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small", loc="best")


def plot_returns(records: Sequence[EpisodeRecord], ids: Sequence[str | None]) -> Plot:
    """Cumulative raw return per episode with strategy changes marked; the first one's rewards."""
    shown = list(records[:MAX_PLOTTED_EPISODES])
    fig = Figure(figsize=(9, 5.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1.3])
    for k, (rec, label) in enumerate(zip(shown, _labels(ids, len(shown)), strict=True)):
        color = f"C{k % 10}"
        top.plot(np.cumsum(rec.steps["rewards"], dtype=np.float64), color=color, label=label)
        if k == 0 and not np.array_equal(rec.steps["rewards"], rec.steps["shaped_rewards"]):
            shaped = np.cumsum(rec.steps["shaped_rewards"], dtype=np.float64)
            top.plot(shaped, color=color, linestyle="--", alpha=0.7, label=f"{label} (shaped)")
        changes = [c.step for c in rec.strategies]
        if changes:
            top.vlines(
                changes,
                0,
                1,
                transform=top.get_xaxis_transform(),
                colors=color,
                alpha=0.3,
                linestyles=":",
                label="strategy change" if k == 0 else None,
            )
    _finish(top, "", "cumulative raw return")
    first = shown[0]
    rewards = first.steps["rewards"].astype(np.float64)
    nonzero = np.flatnonzero(rewards)
    bottom.vlines(nonzero, 0, rewards[nonzero], color="C0", linewidth=1)
    bottom.axhline(0, color="grey", linewidth=0.5)
    _finish(bottom, "step", f"reward ({_labels(ids, 1)[0]})", legend=False)
    return Plot("returns", "Return and reward over steps (dotted: strategy changes)", _png(fig))


def plot_actions(
    records: Sequence[EpisodeRecord], baseline: Sequence[EpisodeRecord] | None = None
) -> Plot:
    """Share of each action, against the baseline's when there is one."""
    hist = action_histogram(records)
    names = list(hist)
    groups = [("analysed", hist)]
    if baseline:
        groups.append(("baseline", action_histogram(baseline)))
    fig = Figure(figsize=(9, 3.8), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(names))
    width = 0.8 / len(groups)
    for k, (label, counts) in enumerate(groups):
        total = max(sum(counts.values()), 1)
        shares = [counts.get(a, 0) / total for a in names]
        ax.bar(x + (k - (len(groups) - 1) / 2) * width, shares, width, label=label)
    many = len(names) > 6
    ax.set_xticks(x, names, rotation=45 if many else 0, ha="right" if many else "center")
    _finish(ax, "action", "share of steps")
    title = "Action histogram" + (" against the baseline" if baseline else "")
    return Plot("actions", title, _png(fig))


def plot_lives(records: Sequence[EpisodeRecord], ids: Sequence[str | None]) -> Plot | None:
    """Lives after each step, lost lives marked; None for games without lives."""
    shown = list(records[:MAX_PLOTTED_EPISODES])
    if all(r.steps["lives"].max(initial=-1) <= 0 for r in shown):  # -1 (or 0) = no lives
        return None
    fig = Figure(figsize=(9, 3), layout="constrained")
    ax = fig.subplots()
    for k, (rec, label) in enumerate(zip(shown, _labels(ids, len(shown)), strict=True)):
        lives = rec.steps["lives"].astype(np.int64)
        ax.step(np.arange(len(lives)), lives, where="post", color=f"C{k % 10}", label=label)
        lost = np.flatnonzero(np.diff(lives) < 0) + 1
        ax.plot(lost, lives[lost], "x", color=f"C{k % 10}")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    _finish(ax, "step", "lives (x: life lost)")
    return Plot("lives", "Lives over steps", _png(fig))


def plot_q(record: EpisodeRecord, label: str, gamma: float) -> Plot | None:
    """Q of the taken action against the realised discounted shaped return; None without Q."""
    q = record.steps["q_taken"].astype(np.float64)
    if not np.isfinite(q).any():
        return None
    g = discounted_returns(record.steps["shaped_rewards"], gamma)
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.subplots()
    ax.plot(q, label="Q(s, a taken)", linewidth=1)
    ax.plot(g, label=f"realised discounted return (gamma {gamma})", linewidth=1)
    if record.truncated and 0 < gamma < 1:
        tail = math.ceil(math.log(0.05) / math.log(gamma))
        ax.axvspan(
            max(record.length - tail, 0),
            record.length,
            color="grey",
            alpha=0.15,
            label="truncated: return unknown",
        )
    _finish(ax, "step", "value")
    return Plot("q", f"Q against realised return ({label})", _png(fig))


def report_plots(
    records: Sequence[EpisodeRecord],
    ids: Sequence[str | None] | None = None,
    *,
    baseline: Sequence[EpisodeRecord] | None = None,
    gamma: float = 0.99,
) -> list[Plot]:
    """Every plot that has data, in report order."""
    labels = list(ids) if ids is not None else [None] * len(records)
    plots = [
        plot_returns(records, labels),
        plot_actions(records, baseline),
        plot_lives(records, labels),
        plot_q(records[0], _labels(labels, 1)[0], gamma),
    ]
    return [p for p in plots if p is not None]
