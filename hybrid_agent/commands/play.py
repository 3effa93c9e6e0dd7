"""``hybrid-agent play MODEL_DIR``: run a trained executor and print raw game returns.

One line per episode (``episode <i>: return <R> length <L>``), then the mean. Episodes run in
lockstep on separate env instances seeded ``seed, seed + 1, ...``, with the env overrides the
model was trained with.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = "Play a trained executor for N episodes and print raw game returns."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model_dir", type=Path, metavar="MODEL_DIR", help="checkpoint directory")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument(
        "--epsilon",
        type=float,
        help="random-action probability (default: the model's eval epsilon, 0.05 on Atari)",
    )


def run(args: argparse.Namespace) -> int:
    from hybrid_agent.envs import make_env
    from hybrid_agent.executor import CheckpointError, load_executor, play_episodes
    from hybrid_agent.executor.evaluation import eval_epsilon

    if args.episodes < 1:
        print("error: --episodes: must be >= 1", file=sys.stderr)
        return 2
    try:
        executor, meta = load_executor(args.model_dir, seed=args.seed)
    except CheckpointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    epsilon = args.epsilon if args.epsilon is not None else eval_epsilon(meta.config, meta.env_id)
    if not 0.0 <= epsilon <= 1.0:
        print(f"error: --epsilon: must be in [0, 1], got {epsilon}", file=sys.stderr)
        return 2
    overrides: dict[str, Any] = dict(meta.env_overrides)
    envs = [make_env(meta.env_id, **overrides) for _ in range(args.episodes)]
    try:
        results = play_episodes(
            executor,
            envs,
            seeds=[args.seed + i for i in range(args.episodes)],
            epsilon=epsilon,
        )
    finally:
        for env in envs:
            env.close()
    for i, (ret, length) in enumerate(zip(results.returns, results.lengths, strict=True)):
        print(f"episode {i}: return {ret:g} length {length}")
    print(
        f"mean return {results.mean_return:g} over {args.episodes} episodes (epsilon {epsilon:g})"
    )
    return 0
