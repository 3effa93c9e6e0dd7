"""The peer study's table and curves, from the result files ``benchmarks.peer_learning`` wrote.

    python -m benchmarks.peer_learning report [--results-dir DIR] [--png FILE]

Per agent and game, over the seeds whose run reached its budget: the final evaluation's mean
(the mean of the seeds' means, with a 95% t interval over seeds), the mean of all final games
pooled, the area under the curve (the time-average of the evaluation means over the budget,
trapezoids), training and evaluation wall time, and training steps/s. Runs still going are
counted apart and drawn dashed. The ratio column is ours / SB3's final mean on the same game.

Then the decisions registered in ``benchmarks/notes/peer_decisions.md``, each once all three
seeds of both sides are complete: every component against the preset alone per game
(Mann-Whitney over the 30 pooled final games, alpha 0.05), and ours as shipped against SB3.
"""

from __future__ import annotations

import json
import math
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

from benchmarks.common import emit_json, print_table
from hybrid_agent.analysis.stats import mann_whitney, welch

# Two-sided 95% quantiles of Student's t by degrees of freedom (n seeds - 1).
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


def load(results_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(results_dir.glob("*.json"))]


def area(points: list[dict[str, Any]], steps: int) -> float:
    """Time-average of the evaluation means from step 0 to ``steps`` (trapezoids)."""
    xs, ys = [p["step"] for p in points], [p["mean"] for p in points]
    total = sum((xs[i + 1] - xs[i]) * (ys[i] + ys[i + 1]) / 2 for i in range(len(xs) - 1))
    return total / steps if steps else math.nan


def summarise(runs: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for run in runs:
        groups[(run["agent"], run["game"])].append(run)
    out = {}
    for key, members in sorted(groups.items()):
        done = [r for r in members if r["complete"]]
        finals = [r["points"][-1]["mean"] for r in done]
        pooled = [x for r in done for x in r["points"][-1]["returns"]]
        n = len(finals)
        half = (
            T95.get(n - 1, 1.96) * statistics.stdev(finals) / math.sqrt(n) if n >= 2 else math.nan
        )
        out[key] = {
            "seeds_complete": n,
            "seeds_running": len(members) - n,
            "final_mean": statistics.fmean(finals) if finals else math.nan,
            "final_ci95": half,
            "final_pooled_mean": statistics.fmean(pooled) if pooled else math.nan,
            "auc": statistics.fmean(area(r["points"], r["steps"]) for r in done)
            if done
            else math.nan,
            "train_wall_s": sum(r["train_wall_s"] for r in done),
            "eval_wall_s": sum(r["eval_wall_s"] for r in done),
            "train_sps": statistics.fmean(r["train_sps"] for r in done if r["train_sps"])
            if any(r["train_sps"] for r in done)
            else math.nan,
            "seeds": [r["seed"] for r in done],
        }
    return out


ALPHA = 0.05
SEEDS = (0, 1, 2)  # a decision waits for all three
COMPONENTS = ("ours_per", "ours_qr", "ours_de")  # each against "ours", the preset alone
SHIPPED = {"videopinball": "ours_guided", "breakout": "ours"}  # ours as shipped, per game


def finals(runs: list[dict[str, Any]], agent: str, game: str) -> dict[int, list[float]] | None:
    """Seed -> its final evaluation's games, once every seed of ``SEEDS`` is complete."""
    done = {
        r["seed"]: r["points"][-1]["returns"]
        for r in runs
        if (r["agent"], r["game"], r["complete"]) == (agent, game, True)
    }
    return {s: done[s] for s in SEEDS} if all(s in done for s in SEEDS) else None


def compare(a: dict[int, list[float]], b: dict[int, list[float]]) -> dict[str, Any]:
    """a against b over their pooled final games; means of the seeds' means beside it."""
    pa, pb = [x for s in SEEDS for x in a[s]], [x for s in SEEDS for x in b[s]]
    _, p = mann_whitney(pa, pb)
    ma, mb = statistics.fmean(pa), statistics.fmean(pb)
    return {
        "mean": ma,
        "base_mean": mb,
        "ratio": ma / mb if mb else math.nan,
        "mann_whitney_p": p,
        "welch_p": welch(pa, pb)[2],
        "seed_means": [statistics.fmean(a[s]) for s in SEEDS],
        "base_seed_means": [statistics.fmean(b[s]) for s in SEEDS],
    }


def verdict(row: dict[str, Any]) -> str:
    """Decision 1's rule: helps / hurts at alpha, else neutral (and none of the three is
    cheaper than the preset, so a neutral component leaves the preset)."""
    if row["mann_whitney_p"] >= ALPHA:
        return "neutral: leaves the preset (not cheaper)"
    return "helps: stays in the preset" if row["mean"] > row["base_mean"] else "hurts: leaves"


def decisions(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The registered decisions whose runs are all complete; the others say what they wait for."""
    out: dict[str, dict[str, Any]] = {}
    for game in sorted({r["game"] for r in runs} & {"videopinball", "breakout"}):
        pairs = [(c, "ours") for c in COMPONENTS] + [(SHIPPED[game], "sb3")]
        for agent, base in pairs:
            a, b = finals(runs, agent, game), finals(runs, base, game)
            key = f"{agent} vs {base} / {game}"
            if a is None or b is None:
                out[key] = {"waiting": "all of seeds 0, 1, 2 complete on both sides"}
                continue
            row = compare(a, b)
            if base == "sb3":
                row["met"] = row["ratio"] >= 1.5
            else:
                row["verdict"] = verdict(row)
            out[key] = row
    return out


def decision_cells(row: dict[str, Any]) -> list[Any]:
    numbers = [row.get(k, math.nan) for k in ("mean", "base_mean", "ratio")]
    tests = [row.get("mann_whitney_p", math.nan), row.get("welch_p", math.nan)]
    if "waiting" in row:
        outcome = "waits for " + row["waiting"]
    else:
        outcome = row.get("verdict") or ("1.5x met" if row["met"] else "1.5x missed")
    return [*numbers, *tests, outcome]


def plot(runs: list[dict[str, Any]], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    games = sorted({r["game"] for r in runs})
    fig, axes = plt.subplots(1, len(games), figsize=(6 * len(games), 4.2), dpi=110, squeeze=False)
    colours: dict[str, str] = {}
    for ax, game in zip(axes[0], games, strict=True):
        for run in sorted(
            (r for r in runs if r["game"] == game), key=lambda r: (r["agent"], r["seed"])
        ):
            colour = colours.setdefault(run["agent"], f"C{len(colours)}")
            xs = [p["step"] for p in run["points"]]
            ys = [p["mean"] for p in run["points"]]
            first = all(c != run["agent"] for c in ax.get_legend_handles_labels()[1])
            ax.plot(
                xs,
                ys,
                "o-" if run["complete"] else "o--",
                color=colour,
                ms=3,
                lw=1.2,
                alpha=0.85,
                label=run["agent"] if first else None,
            )
        first_run = next(r for r in runs if r["game"] == game)
        ax.set_title(
            f"{game}: eval mean of {first_run['eval_episodes']} games (epsilon "
            f"{first_run.get('eval_epsilon', 0.05)}) per seed",
            fontsize=9,
        )
        ax.set_xlabel("agent steps")
        ax.set_ylabel("raw game score")
        ax.xaxis.set_major_formatter("{x:,.0f}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def report(results_dir: Path, png: Path) -> None:
    runs = load(results_dir)
    if not runs:
        raise SystemExit(f"no result files in {results_dir}")
    table = summarise(runs)
    sb3 = {game: row["final_mean"] for (agent, game), row in table.items() if agent == "sb3"}
    rows = []
    for (agent, game), row in table.items():
        ratio = row["final_mean"] / sb3[game] if sb3.get(game) else math.nan
        row["ratio_to_sb3"] = ratio
        rows.append(
            [
                f"{agent} / {game}",
                f"{row['seeds_complete']} (+{row['seeds_running']})",
                row["final_mean"],
                row["final_ci95"],
                row["final_pooled_mean"],
                row["auc"],
                ratio,
                row["train_wall_s"] / 3600,
                row["eval_wall_s"] / 3600,
                row["train_sps"],
            ]
        )
    print_table(
        "Peer study (final = the last evaluation; +- = 95% t interval over seeds)",
        [
            "agent / game",
            "seeds",
            "final mean",
            "+-",
            "pooled",
            "AUC",
            "/ SB3",
            "train h",
            "eval h",
            "steps/s",
        ],
        rows,
    )
    decided = decisions(runs)
    print_table(
        "Registered decisions (benchmarks/notes/peer_decisions.md): pooled final games",
        ["comparison", "mean", "base", "ratio", "Mann-Whitney p", "Welch p", "outcome"],
        [[key, *decision_cells(row)] for key, row in decided.items()],
    )
    plot(runs, png)
    emit_json(
        {
            "png": str(png),
            "table": {f"{a}/{g}": v for (a, g), v in table.items()},
            "decisions": decided,
        }
    )
