"""Video Pinball learning curve of our DQN: raw game score vs env steps, beside a random agent.

    python -m benchmarks.learning_curve [--steps 250000] [--eval-every 25000] [--eval-episodes 10]

Trains the ``videopinball`` preset on ``ALE/VideoPinball-v5`` (our DQN preprocessing) and,
at step 0 and every ``--eval-every`` env steps, pauses to play ``--eval-episodes`` full games on a
separate env with epsilon-greedy actions (epsilon ``--eval-epsilon``, 0.05 by default). Scores
are the game's own (no shaping, no clipping), measured exactly like ``benchmarks.random_agent``:
same env, same episode protocol (``benchmarks.common.play_episodes``). The random agent's mean
is drawn as a line; it is measured at the start (30 episodes) unless ``--random-json`` names an
earlier ``random_agent --out`` result.

Writes, under ``--out``: ``learning_curve.csv`` (one row per evaluation, appended as it goes),
``learning_curve.png`` (redrawn after each evaluation, so a stopped run still has its plot),
``random_agent.json`` and the training run directory (``run/``: metrics, checkpoints).
``--plot-only`` redraws the PNG from an existing CSV.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    TrainClock,
    add_config_argument,
    add_threads_argument,
    describe,
    emit_json,
    log,
    machine_info,
    our_config,
    positive_int,
    print_table,
    set_threads,
)

ENV_ID = "ALE/VideoPinball-v5"
CLOCK_FILE = "train_clock.json"  # training seconds at the last checkpoint, for --resume
EVAL_SEED = 1_000_000  # evaluation games use seeds EVAL_SEED + i, the same at every evaluation


@dataclass
class EvalRow:
    step: int
    train_wall_s: float
    eval_mean: float
    eval_median: float
    eval_std: float
    eval_min: float
    eval_max: float
    eval_episodes: int


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.learning_curve", description=__doc__.splitlines()[0]
    )
    p.add_argument("--steps", type=positive_int, default=250_000, help="env steps of training")
    p.add_argument(
        "--env-id",
        default=ENV_ID,
        help="another ALE game, e.g. ALE/Breakout-v5 for the learner regression check",
    )
    p.add_argument("--preset", default="videopinball", help="the DQN preset to start from")
    p.add_argument("--eval-every", type=positive_int, default=25_000)
    p.add_argument("--eval-episodes", type=positive_int, default=10)
    p.add_argument(
        "--final-eval-episodes", type=positive_int, default=30, help="games at the last step"
    )
    p.add_argument("--eval-epsilon", type=float, default=0.05)
    p.add_argument("--learning-starts", type=int, help="override the preset's 10,000")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-episode-steps",
        type=positive_int,
        help="truncate training, evaluation and random-agent episodes (quick smoke runs only: "
        "an agent that never launches the ball otherwise plays to the 27,000-step cap)",
    )
    add_threads_argument(p, default=2)
    add_config_argument(p)
    p.add_argument("--out", type=Path, default=Path("runs/bench/learning_curve"))
    p.add_argument("--random-json", type=Path, help="reuse a `random_agent --out` result")
    p.add_argument(
        "--random-episodes", type=positive_int, default=30, help="when measuring it here"
    )
    p.add_argument("--plot-only", action="store_true", help="redraw the PNG from the CSV")
    p.add_argument(
        "--planner",
        choices=("none", "rules"),
        default="none",
        help="'rules': the rules planner's strategies steer the training episodes (sync, every "
        "100 steps) -- with --set guide_margin=M the executor also learns their rules' actions; "
        "evaluations always play the executor alone",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue a stopped run in --out from its newest checkpoint (the CSV keeps its rows; "
        "train_wall_s goes on from the seconds recorded at that checkpoint)",
    )
    return p.parse_args(argv)


def random_baseline(args: argparse.Namespace) -> dict[str, Any]:
    """The random agent measured under this run's protocol (read back if already measured)."""
    from benchmarks.random_agent import measure

    path = args.random_json or args.out / "random_agent.json"
    if path.exists():
        loaded: dict[str, Any] = json.loads(path.read_text())
        protocol = (loaded.get("env_id"), loaded.get("max_episode_steps"))
        if protocol != (args.env_id, args.max_episode_steps):
            raise SystemExit(
                f"{path}: random agent measured on {protocol[0]} with max_episode_steps="
                f"{protocol[1]}, this run uses {args.env_id} with {args.max_episode_steps}"
            )
        return loaded
    if args.random_json is not None:
        raise SystemExit(f"--random-json: {path} does not exist")
    log(f"[learning_curve] measuring the random agent ({args.random_episodes} episodes)")
    result = measure(args.env_id, args.random_episodes, args.seed, args.max_episode_steps)
    path.write_text(json.dumps(result, indent=1) + "\n")
    return result


def record_seconds(path: Path, step: int, seconds: float) -> None:
    """Training seconds at a checkpoint's step, so that ``--resume`` continues the clock."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"step": step, "train_wall_s": seconds}) + "\n")
    os.replace(tmp, path)


def resumed_seconds(path: Path, step: int) -> float:
    """The training seconds recorded at ``step``; NaN (reported as unknown) when none were."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        saved = {}
    if saved.get("step") == step:
        return float(saved["train_wall_s"])
    log(
        f"[learning_curve] no training time recorded at step {step} in {path}: "
        "train_wall_s of the rows from here on is unknown (nan)"
    )
    return math.nan


def read_rows(path: Path) -> list[EvalRow]:
    def parse(name: str, text: str) -> Any:
        return int(text) if name in {"step", "eval_episodes"} else float(text)

    with path.open() as f:
        return [EvalRow(**{k: parse(k, v) for k, v in r.items()}) for r in csv.DictReader(f)]


def append_row(path: Path, row: EvalRow) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[fl.name for fl in fields(EvalRow)])
        if new:
            writer.writeheader()
        writer.writerow(asdict(row))


def plot(rows: list[EvalRow], baseline: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r.step for r in rows])
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=120)
    ax.fill_between(
        steps,
        [r.eval_min for r in rows],
        [r.eval_max for r in rows],
        alpha=0.15,
        label="eval min..max",
    )
    ax.plot(steps, [r.eval_mean for r in rows], "o-", label="eval mean")
    ax.plot(steps, [r.eval_median for r in rows], "s--", ms=3, lw=1, label="eval median")
    ax.axhline(
        baseline["mean"],
        color="grey",
        ls="-",
        label=f"random mean ({baseline['episodes']} ep): {baseline['mean']:,.0f}",
    )
    ax.axhline(
        baseline["median"], color="grey", ls=":", label=f"random median: {baseline['median']:,.0f}"
    )
    ax.xaxis.set_major_formatter("{x:,.0f}")
    ax.yaxis.set_major_formatter("{x:,.0f}")
    ax.set_xlabel("env steps (agent steps; 4 frames each)")
    ax.set_ylabel("raw game score per episode")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(
    args: argparse.Namespace, baseline: dict[str, Any], csv_path: Path, png_path: Path, title: str
) -> list[EvalRow]:
    from hybrid_agent.envs import EnvSpec
    from hybrid_agent.executor import DQN, latest_checkpoint
    from hybrid_agent.executor.config import PRESET_ENV_OVERRIDES, PRESET_ENVS

    # This script evaluates on its own schedule; the preset's checkpoints stay on.
    fixed: dict[str, Any] = {"eval_every": 0}
    if args.learning_starts is not None:
        fixed["learning_starts"] = args.learning_starts
    config = our_config(args.preset, args.set, **fixed)
    own_env = PRESET_ENVS.get(args.preset) == args.env_id
    env_overrides: dict[str, Any] = dict(
        PRESET_ENV_OVERRIDES.get(args.preset, {}) if own_env else {}
    )
    if args.max_episode_steps is not None:
        env_overrides["max_episode_steps"] = args.max_episode_steps
    rows: list[EvalRow] = []
    clock_path = args.out / CLOCK_FILE
    start_seconds = 0.0
    if args.resume:
        found = latest_checkpoint(args.out / "run")
        if found is None:
            raise SystemExit(f"--resume: no resumable checkpoint under {args.out}/run/checkpoints")
        dqn = DQN.load(found, resume=True, run_dir=args.out / "run")
        rows = [r for r in read_rows(csv_path) if r.step <= dqn.num_timesteps]
        log(f"[learning_curve] resumed at step {dqn.num_timesteps} from {found}")
        start_seconds = resumed_seconds(clock_path, dqn.num_timesteps)
    else:
        env_spec = EnvSpec(args.env_id, env_overrides)
        dqn = DQN(config=config, env=env_spec, seed=args.seed, run_dir=args.out / "run")
    clock = TrainClock(start_seconds)

    def evaluate(step: int, episodes: int) -> None:
        train_seconds = clock.seconds
        with clock.paused():
            # same protocol as the random agent: make_env, episode i reset with seed + i, raw
            # game score of full games; exploration from its own RNG (training is unperturbed)
            returns = dqn.evaluate(episodes, epsilon=args.eval_epsilon, seed=EVAL_SEED)
        s = describe(returns)
        row = EvalRow(
            step=step,
            train_wall_s=train_seconds,
            eval_mean=s["mean"],
            eval_median=s["median"],
            eval_std=s["std"],
            eval_min=s["min"],
            eval_max=s["max"],
            eval_episodes=len(returns),
        )
        rows.append(row)
        append_row(csv_path, row)
        plot(rows, baseline, png_path, title)
        log(f"[learning_curve] {asdict(row)}")

    def on_step(progress: Any) -> None:
        every = dqn.config.schedule.checkpoint_every
        if every and progress.step % every == 0:  # the checkpoint of this step is written
            record_seconds(clock_path, progress.step, clock.seconds)
        # the last point is taken after learn(), with as many games as the random agent had
        if progress.step % args.eval_every == 0 and progress.step < args.steps:
            evaluate(progress.step, args.eval_episodes)

    strategist = None
    if args.planner == "rules":
        from hybrid_agent.planner.rules import RulesPlanner
        from hybrid_agent.training.strategist import PlanningStrategist

        strategist = PlanningStrategist.for_dqn(dqn, RulesPlanner())
    if not rows:
        evaluate(0, args.eval_episodes)
    try:
        remaining = max(args.steps - dqn.num_timesteps, 0)
        dqn.learn(remaining, callback=on_step, progress_bar=True, strategist=strategist)
    finally:
        if strategist is not None:
            strategist.close()
    evaluate(dqn.num_timesteps, args.final_eval_episodes)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    set_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = args.out / "learning_curve.csv", args.out / "learning_curve.png"
    baseline = random_baseline(args)
    cap = (
        "108k-frame cap"
        if args.max_episode_steps is None
        else f"episodes cut at {args.max_episode_steps} steps"
    )
    title = (
        f"Our DQN ({args.preset} preset) on {args.env_id}\n"
        f"sticky actions 0.25, noop 30, frameskip 4, {cap}; "
        f"eval epsilon {args.eval_epsilon:g}, {args.eval_episodes} games per point "
        f"({args.final_eval_episodes} at the end)"
    )
    if args.plot_only:
        rows = read_rows(csv_path)
        plot(rows, baseline, png_path, title)
    else:
        if csv_path.exists() and not args.resume:
            raise SystemExit(
                f"{csv_path} exists: pick another --out, --resume, or --plot-only to redraw"
            )
        rows = train(args, baseline, csv_path, png_path, title)
    print_table(
        title,
        ["step", "train s", "mean", "median", "std", "min", "max", "episodes"],
        [
            [
                r.step,
                r.train_wall_s,
                r.eval_mean,
                r.eval_median,
                r.eval_std,
                r.eval_min,
                r.eval_max,
                r.eval_episodes,
            ]
            for r in rows
        ],
    )
    final = rows[-1]
    emit_json(
        {
            "final_step": final.step,
            "final_eval_mean": final.eval_mean,
            "best_eval_mean": max(r.eval_mean for r in rows),
            "random_mean": baseline["mean"],
            "random_median": baseline["median"],
            # None where the random agent scored nothing (short smoke runs): no ratio to it
            "final_vs_random": final.eval_mean / baseline["mean"] if baseline["mean"] else None,
            "train_sps": final.step / final.train_wall_s if final.train_wall_s else None,
            "csv": str(csv_path),
            "png": str(png_path),
            "config_overrides": args.set,
            **machine_info(args.threads),
        }
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
