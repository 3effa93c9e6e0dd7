"""A uniformly random agent, measured with our DQN preprocessing: the floor of the learning curve.

    python -m benchmarks.random_agent [--episodes 30] [--seed 0] [--env-id ALE/VideoPinball-v5]

Plays ``--episodes`` full games (game over or v5's 108,000-frame cap) on
``make_env(env_id)`` — frameskip 4, sticky actions 0.25, up to 30 no-ops, FIRE on reset —
sampling actions uniformly, and reports the raw game score. Episode ``i`` is reset with seed
``seed + i`` (see ``benchmarks.common.play_episodes``), the same protocol the learning curve
uses for its evaluations. Variance is large: quote the mean over at least 30 episodes.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import (
    describe,
    emit_json,
    log,
    machine_info,
    play_episodes,
    positive_int,
    print_table,
)

DEFAULT_ENV = "ALE/VideoPinball-v5"


def measure(
    env_id: str, episodes: int, seed: int, max_episode_steps: int | None = None
) -> dict[str, Any]:
    """Scores of a uniformly random agent; the dict the learning curve reads as its baseline.

    ``max_episode_steps`` (None = the game's own end or v5's frame cap) truncates episodes.
    """
    from hybrid_agent.envs import make_env

    overrides: dict[str, Any] = {}
    if max_episode_steps is not None:
        overrides["max_episode_steps"] = max_episode_steps
    env = make_env(env_id, seed=seed, **overrides)  # seed: the action space, for repeatable actions
    start = time.perf_counter()
    returns, lengths = play_episodes(
        lambda _obs: int(env.action_space.sample()), env, episodes, seed
    )
    seconds = time.perf_counter() - start
    env.close()
    return {
        "env_id": env_id,
        "seed": seed,
        "episodes": episodes,
        "max_episode_steps": max_episode_steps,
        **{k: v for k, v in describe(returns).items() if k != "n"},
        "mean_length": sum(lengths) / len(lengths),
        "steps": sum(lengths),
        "wall_s": seconds,
        "returns": returns,
        "lengths": lengths,
    }


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.random_agent", description=__doc__.splitlines()[0]
    )
    p.add_argument("--episodes", type=positive_int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env-id", default=DEFAULT_ENV)
    p.add_argument(
        "--max-episode-steps",
        type=positive_int,
        help="truncate episodes (default: no cap but the game's)",
    )
    p.add_argument("--out", type=Path, help="also write the result JSON to this file")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    log(f"[random_agent] {args.episodes} episodes of {args.env_id}, seed {args.seed}")
    result = measure(args.env_id, args.episodes, args.seed, args.max_episode_steps)
    print_table(
        f"Random agent on {args.env_id}: raw score, {args.episodes} episodes, seed {args.seed}",
        ["episodes", "mean", "median", "std", "min", "max", "mean length", "steps", "SPS"],
        [
            [
                result["episodes"],
                result["mean"],
                result["median"],
                result["std"],
                result["min"],
                result["max"],
                result["mean_length"],
                result["steps"],
                result["steps"] / result["wall_s"],
            ]
        ],
    )
    result.update(machine_info())
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    emit_json(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
