"""Steps and wall time to solve CartPole-v1: our ``cartpole`` preset vs SB3 with RL-Zoo settings.

    python -m benchmarks.cartpole_quality [--seeds 5] [--eval-every 1000] [--threads 2]

Per seed and side: train on ``make_env("CartPole-v1")`` for at most 50,000 env steps; every
``--eval-every`` env steps, pause and play 20 greedy episodes on a separate evaluation env (the
same episode seeds for both sides); stop at the first evaluation whose mean return is >= 475.
Reported: env steps at that evaluation and the training wall time up to it. Evaluation time is
excluded from the wall time (it is reported separately) because a better policy plays longer
episodes and would otherwise be charged for being good.

SB3's settings are RL-Zoo's ``hyperparams/dqn.yml`` CartPole-v1 entry ("almost tuned"):
MlpPolicy [256, 256], lr 2.3e-3, batch 64, buffer 100k, learning_starts 1000, gamma 0.99,
target_update_interval 10, train_freq 256, gradient_steps 128, exploration_fraction 0.16,
exploration_final_eps 0.04, n_timesteps 5e4.

``wall_ratio`` is our median wall time to solve / SB3's. A seed that never solves counts with
the wall time of its whole 50k-step run (a lower bound of its time to solve).
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from benchmarks.common import (
    TrainClock,
    add_config_argument,
    add_threads_argument,
    emit_json,
    log,
    machine_info,
    our_config,
    play_episodes,
    positive_int,
    print_table,
    require_sb3,
    set_threads,
    warn_if_busy,
)

ENV_ID = "CartPole-v1"
THRESHOLD = 475.0
EVAL_EPISODES = 20
MAX_STEPS = 50_000
EVAL_SEED = 10_000  # evaluation episodes use seeds EVAL_SEED + i, apart from training seeds

# rl-baselines3-zoo hyperparams/dqn.yml, CartPole-v1 (n_timesteps 5e4)
RL_ZOO_TIMESTEPS = 50_000
RL_ZOO_CARTPOLE: dict[str, Any] = {
    "learning_rate": 2.3e-3,
    "batch_size": 64,
    "buffer_size": 100_000,
    "learning_starts": 1000,
    "gamma": 0.99,
    "target_update_interval": 10,
    "train_freq": 256,
    "gradient_steps": 128,
    "exploration_fraction": 0.16,
    "exploration_final_eps": 0.04,
    "policy_kwargs": {"net_arch": [256, 256]},
}

Policy = Callable[[np.ndarray], int]


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.cartpole_quality", description=__doc__.splitlines()[0]
    )
    p.add_argument("--seeds", type=positive_int, default=5, help="seeds 0..K-1 for each side")
    p.add_argument(
        "--eval-every", type=positive_int, default=1000, help="env steps between evaluations"
    )
    p.add_argument("--max-steps", type=positive_int, default=MAX_STEPS, help="cap per seed")
    p.add_argument("--sides", nargs="+", choices=("ours", "sb3"), default=["ours", "sb3"])
    add_threads_argument(p, default=2)
    add_config_argument(p)
    return p.parse_args(argv)


@dataclass
class SolveTracker:
    """Evaluates every ``every`` steps; remembers the first step whose evaluation solved it."""

    every: int
    eval_env: Any
    clock: TrainClock = field(default_factory=TrainClock)
    solved_at: int | None = None
    train_seconds: float = 0.0
    best_mean: float = -np.inf

    def should_stop(self, step: int, policy: Policy) -> bool:
        """Call once per env step; True once an evaluation mean reaches the threshold."""
        if step % self.every != 0:
            return False
        self.train_seconds = self.clock.seconds
        with self.clock.paused():
            returns, _ = play_episodes(policy, self.eval_env, EVAL_EPISODES, EVAL_SEED)
        mean = float(np.mean(returns))
        self.best_mean = max(self.best_mean, mean)
        if mean >= THRESHOLD:
            self.solved_at = step
            return True
        return False

    def finish(self) -> None:
        """Close the clock of a run that ended without solving."""
        if self.solved_at is None:
            self.train_seconds = self.clock.seconds


@dataclass
class SeedResult:
    side: str
    seed: int
    solved: bool
    steps: int | None
    train_seconds: float
    eval_seconds: float
    best_eval_mean: float


def run_ours(seed: int, args: argparse.Namespace) -> SolveTracker:
    from hybrid_agent.envs import EnvSpec, make_env
    from hybrid_agent.executor import DQN

    # The preset's own periodic evaluation is switched off: this benchmark evaluates both sides
    # the same way, outside the training clock. No run_dir: no metric files (SB3 writes none).
    config = our_config("cartpole", args.set, eval_every=0)
    dqn = DQN(config=config, env=EnvSpec(ENV_ID), seed=seed)

    def policy(obs: np.ndarray) -> int:
        return dqn.executor.act(obs).action  # greedy

    tracker = SolveTracker(every=args.eval_every, eval_env=make_env(ENV_ID))
    tracker.clock.restart()
    dqn.learn(
        args.max_steps,
        callback=lambda progress: not tracker.should_stop(progress.step, policy),
        progress_bar=False,
    )
    tracker.finish()
    return tracker


def run_sb3(seed: int, args: argparse.Namespace) -> SolveTracker:
    require_sb3()
    from stable_baselines3 import DQN as SB3DQN
    from stable_baselines3.common.callbacks import BaseCallback

    from hybrid_agent.envs import make_env

    # The Zoo's exploration_fraction is of its 50k-step run; rescaled so that the decay ends at
    # the same step (8,000) whatever --max-steps is.
    fraction = RL_ZOO_CARTPOLE["exploration_fraction"] * RL_ZOO_TIMESTEPS / args.max_steps
    model = SB3DQN(
        "MlpPolicy",
        make_env(ENV_ID, seed=seed),
        seed=seed,
        device="cpu",
        **{**RL_ZOO_CARTPOLE, "exploration_fraction": fraction},
    )

    def policy(obs: np.ndarray) -> int:
        return int(model.predict(obs, deterministic=True)[0])

    tracker = SolveTracker(every=args.eval_every, eval_env=make_env(ENV_ID))

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            return not tracker.should_stop(self.num_timesteps, policy)

    tracker.clock.restart()
    model.learn(total_timesteps=args.max_steps, callback=Evaluate(), progress_bar=False)
    tracker.finish()
    return tracker


SIDES = {"ours": run_ours, "sb3": run_sb3}


def median_wall(results: list[SeedResult]) -> float:
    return statistics.median(r.train_seconds for r in results)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    warn_if_busy()
    set_threads(args.threads)
    by_side: dict[str, list[SeedResult]] = {side: [] for side in args.sides}
    for seed in range(args.seeds):
        for side in args.sides:
            tracker = SIDES[side](seed, args)
            result = SeedResult(
                side=side,
                seed=seed,
                solved=tracker.solved_at is not None,
                steps=tracker.solved_at,
                train_seconds=tracker.train_seconds,
                eval_seconds=tracker.clock.paused_seconds,
                best_eval_mean=tracker.best_mean,
            )
            by_side[side].append(result)
            log(f"[cartpole_quality] {asdict(result)}")

    rows = [
        [r.side, r.seed, r.solved, r.steps, r.train_seconds, r.eval_seconds, r.best_eval_mean]
        for side in args.sides
        for r in by_side[side]
    ]
    print_table(
        f"{ENV_ID}: steps and training wall time to eval mean >= {THRESHOLD:g} "
        f"({EVAL_EPISODES} greedy episodes every {args.eval_every} steps, cap {args.max_steps}, "
        f"{args.threads} torch threads)",
        ["side", "seed", "solved", "steps", "train s", "eval s", "best eval"],
        rows,
    )
    out: dict[str, Any] = {}
    if "ours" in by_side:
        out["solved"] = sum(r.solved for r in by_side["ours"])
    out["seeds"] = args.seeds
    if {"ours", "sb3"} <= by_side.keys():
        out["wall_ratio"] = median_wall(by_side["ours"]) / median_wall(by_side["sb3"])
    for side, results in by_side.items():
        out[f"{side}_solved"] = sum(r.solved for r in results)
        out[f"{side}_steps"] = [r.steps for r in results]
        out[f"{side}_wall_s"] = [round(r.train_seconds, 3) for r in results]
        out[f"{side}_eval_s"] = [round(r.eval_seconds, 3) for r in results]
        out[f"{side}_median_wall_s"] = median_wall(results)
    out.update(
        eval_every=args.eval_every,
        max_steps=args.max_steps,
        threshold=THRESHOLD,
        config_overrides=args.set,
    )
    emit_json({**out, **machine_info(args.threads)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
