"""What prioritized replay, the quantile head and the data-efficient schedule cost in training
speed and replay memory.

    python -m benchmarks.component_cost [--rounds 3] [--steps 2000] [--learning-starts 2000]

Each variant of the ``videopinball`` preset trains in its own child process
(``benchmarks.train_throughput --side ours``: training-phase steps/s after ``learning_starts``,
replay bytes per transition) on Video Pinball; the variants alternate, round after round, so a
drift of the machine's speed falls on all of them. Reported per variant: the median steps/s over
the rounds and its ratio to the plain preset's (the issue's target: prioritized replay within
10%), and replay bytes per transition against SB3's 56,468 (``train_throughput``'s figure for
SB3 with its default ``optimize_memory_usage=False``; target <= 0.15x).
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Sequence

from benchmarks.common import (
    add_threads_argument,
    emit_json,
    log,
    machine_info,
    positive_int,
    print_table,
    run_child,
    warn_if_busy,
)

SB3_BYTES_PER_TRANSITION = 56_468  # train_throughput, SB3 2.9.2, replay 100k (RESULTS.md)
VARIANTS = {
    "preset": [],
    "prioritized": ["--set", "replay.prioritized=true"],
    "quantile": ["--set", "network.head=quantile"],
    # The peer study's ours_de: four times the updates per env step, the target synced every 1k.
    "data_efficient": [
        "--set",
        "schedule.train_freq=1",
        "--set",
        "schedule.target_update_interval=1000",
    ],
}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.component_cost")
    p.add_argument("--rounds", type=positive_int, default=3)
    p.add_argument("--steps", type=positive_int, default=2000, help="training-phase steps")
    p.add_argument("--learning-starts", type=positive_int, default=2000)
    p.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS))
    add_threads_argument(p, default=1)
    args = p.parse_args(argv)
    warn_if_busy()
    shared = ["--side", "ours", "--steps", str(args.steps), "--threads", str(args.threads)]
    shared += ["--learning-starts", str(args.learning_starts)]
    runs: dict[str, list[dict]] = {v: [] for v in args.variants}
    for r in range(args.rounds):
        for variant in args.variants:
            log(f"[component_cost] round {r + 1}/{args.rounds}: {variant}")
            runs[variant].append(
                run_child("benchmarks.train_throughput", [*shared, *VARIANTS[variant]])
            )
    base = statistics.median(x["sps"] for x in runs[args.variants[0]])
    rows, out = [], {}
    for variant, results in runs.items():
        sps = statistics.median(x["sps"] for x in results)
        per = results[0]["replay_bytes_per_transition"]
        out[variant] = {
            "sps_median": sps,
            "sps_rounds": [x["sps"] for x in results],
            "sps_ratio_to_preset": sps / base,
            "replay_bytes_per_transition": per,
            "replay_ratio_to_sb3": per / SB3_BYTES_PER_TRANSITION,
        }
        rows.append([variant, sps, sps / base, per, per / SB3_BYTES_PER_TRANSITION])
    print_table(
        f"Training cost of the components (Video Pinball preset, {args.steps} training steps, "
        f"median of {args.rounds} alternating rounds)",
        ["variant", "steps/s", "/ preset", "replay B/transition", "/ SB3"],
        rows,
    )
    emit_json({"variants": out, **machine_info(args.threads)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
