"""Latency of one ``Executor.act`` call: dueling Nature CNN and MLP, with and without a strategy
(and with a strategy of 8 rules of 4 comparisons each, evaluated every call).

    python -m benchmarks.act_latency [--calls 2000] [--warmup 200] [--threads 2]

Networks are built from the ``videopinball`` preset (dueling Nature CNN on uint8 (4, 84, 84)
frames, with the preset's bf16/channels_last speed settings, plus the same net in plain fp32 for
comparison) and the ``cartpole`` preset (MLP 256x256). Observations are real ones, collected by
a random agent on ``make_env``; the calls cycle through them. The strategy case sets an action
bias, an allowed-actions mask and an epsilon override, so every part of the strategy path runs
(the forward pass happens on every call, exploring or not). Each call is timed on its own with
``perf_counter_ns``; the table shows median, p99 and mean in milliseconds.
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import (
    add_threads_argument,
    describe,
    emit_json,
    log,
    machine_info,
    positive_int,
    print_table,
    set_threads,
    warn_if_busy,
)

OBS_POOL = 64


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.act_latency", description=__doc__.splitlines()[0]
    )
    p.add_argument(
        "--calls", type=positive_int, default=2000, help="timed calls per case (after warm-up)"
    )
    p.add_argument("--warmup", type=int, default=200, help="untimed calls per case first")
    p.add_argument("--seed", type=int, default=0)
    add_threads_argument(p, default=2)
    return p.parse_args(argv)


def observations(env_id: str, seed: int) -> tuple[list[np.ndarray], list[str]]:
    """A pool of real observations of ``env_id`` and its action names."""
    from hybrid_agent.envs import action_names, make_env

    env = make_env(env_id, seed=seed)
    obs, _ = env.reset(seed=seed)
    pool = [np.asarray(obs)]
    while len(pool) < OBS_POOL:
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
        pool.append(np.asarray(obs))
    names = action_names(env)
    env.close()
    return pool, names


def time_calls(
    executor: Any,
    pool: list[np.ndarray],
    strategy: Any,
    args: argparse.Namespace,
    features: dict[str, float] | None = None,
) -> list[float]:
    """Milliseconds of each of ``args.calls`` calls, after ``args.warmup`` untimed ones."""
    cycle = itertools.cycle(pool)
    for _ in range(args.warmup):
        executor.act(next(cycle), strategy, features=features)
    out = []
    for _ in range(args.calls):
        obs = next(cycle)
        t0 = time.perf_counter_ns()
        executor.act(obs, strategy, features=features)
        out.append((time.perf_counter_ns() - t0) / 1e6)
    return out


def eight_rules(names: list[str], base: Any) -> tuple[Any, dict[str, float]]:
    """``base`` plus 8 rules of 4 comparisons each, and features on which only the last
    comparison of every rule fails: the most work rule evaluation can take (32 comparisons)."""
    from hybrid_agent.contracts import Condition, StrategyRule

    features = {f"f{i}": float(i) for i in range(4)}
    rules = [
        StrategyRule(
            when=[Condition(feature=f"f{i}", op=">=", value=float(i)) for i in range(3)]
            + [Condition(feature="f3", op="<", value=float(-r))],
            action_bias={names[r % len(names)]: 1.0},
            allowed_actions=names[: max(2, len(names) - 1)],
        )
        for r in range(8)
    ]
    return base.model_copy(update={"rules": rules}), features


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    warn_if_busy()
    set_threads(args.threads)
    from hybrid_agent.contracts import Strategy
    from hybrid_agent.executor import Executor, build_q_network, get_preset

    cases = {
        # name: (preset, env id, use the preset's bf16/channels_last options)
        "cnn": ("videopinball", "ALE/VideoPinball-v5", True),
        "cnn_fp32": ("videopinball", "ALE/VideoPinball-v5", False),
        "mlp": ("cartpole", "CartPole-v1", True),
    }
    rows, out = [], {}
    for name, (preset, env_id, speed) in cases.items():
        pool, names = observations(env_id, args.seed)
        config = get_preset(preset)
        network = build_q_network(config, pool[0].shape, len(names), speed=speed).eval()
        executor = Executor(networks={"default": network}, action_names=names, seed=args.seed)
        strategy = Strategy(
            action_bias={names[0]: 0.5, names[-1]: -0.25},
            allowed_actions=names[: max(2, len(names) - 1)],
            epsilon=0.05,
            rationale="latency benchmark",
        )
        for with_strategy in (False, True):
            label = f"{name}_strategy" if with_strategy else name
            log(f"[act_latency] {label}: {args.calls} calls on {env_id}")
            stats = describe(time_calls(executor, pool, strategy if with_strategy else None, args))
            rows.append([label, stats["median"], stats["p99"], stats["mean"], stats["n"]])
            out[f"{label}_median_ms"] = stats["median"]
            out[f"{label}_p99_ms"] = stats["p99"]
        ruled, features = eight_rules(names, strategy)
        label = f"{name}_rules8"
        log(f"[act_latency] {label}: {args.calls} calls on {env_id}")
        stats = describe(time_calls(executor, pool, ruled, args, features))
        rows.append([label, stats["median"], stats["p99"], stats["mean"], stats["n"]])
        out[f"{label}_median_ms"] = stats["median"]
        out[f"{label}_p99_ms"] = stats["p99"]
    print_table(
        f"Executor.act latency, ms ({args.threads} torch threads; cnn = the videopinball preset's "
        f"network with its speed options, cnn_fp32 = the same without them)",
        ["case", "median", "p99", "mean", "calls"],
        rows,
    )
    emit_json({**out, "calls": args.calls, **machine_info(args.threads)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
