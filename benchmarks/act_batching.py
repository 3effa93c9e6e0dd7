"""Act throughput with and without the act batcher: 1, 8 and 32 concurrent clients, Video
Pinball's Nature CNN and CartPole's MLP, in one run.

    python -m benchmarks.act_batching [--requests 500] [--clients 1 8 32] [--threads 1]
        [--max-batch 32] [--window-ms 2.0]

Library level, no HTTP: each client is a thread with its own `Executor` (as each service
session has) around the one shared network, sending its next request as soon as the previous
answer arrived (closed loop). Two sides per case, same clients, same observations:

- `unbatched`: each request is its client's own `Executor.act`, one at a time under one lock,
  as the service's event loop runs them today (one forward per request);
- `batched`: each request goes through one `ActBatcher` (`submit(...).result()`), which runs
  one forward per batch on its worker thread.

Networks are untrained, built from the `videopinball` preset (dueling Nature CNN on uint8
(4, 84, 84) stacks, with its bf16/channels_last speed options) and the `cartpole` preset (MLP
256x256); observations are random (the cost of a forward does not depend on the pixels).
Latency is per request, from the call to its answer. The JSON last line has, per case,
req/s, p50 and p99 in ms, the mean batch size, and `*_ratio` = batched req/s / unbatched req/s.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable, Sequence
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
WARMUP = 20  # untimed requests per client before each side
NETS = {
    # name: (preset, observation shape, number of actions, observation dtype)
    "vp_cnn": ("videopinball", (4, 84, 84), 9, np.uint8),
    "cartpole_mlp": ("cartpole", (4,), 2, np.float32),
}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.act_batching", description=__doc__.splitlines()[0]
    )
    p.add_argument("--requests", type=positive_int, default=500, help="timed requests per client")
    p.add_argument("--clients", type=positive_int, nargs="+", default=[1, 8, 32])
    p.add_argument("--nets", nargs="+", choices=sorted(NETS), default=sorted(NETS))
    p.add_argument("--max-batch", type=positive_int, default=32)
    p.add_argument("--window-ms", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0)
    add_threads_argument(p, default=1)  # the service runs torch on one thread by default
    return p.parse_args(argv)


def run_clients(
    n_clients: int, requests: int, one: Callable[[int, np.ndarray], None], pool: list[np.ndarray]
) -> tuple[list[float], float]:
    """Per-request latencies (ms) of `n_clients` closed-loop threads, and the wall seconds of
    the timed part (all clients start it together, after their warm-up)."""
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    barrier = threading.Barrier(n_clients + 1)

    def client(k: int) -> None:
        for i in range(WARMUP):
            one(k, pool[(k + i) % len(pool)])
        barrier.wait()
        out = latencies[k]
        for i in range(requests):
            t0 = time.perf_counter_ns()
            one(k, pool[(k * 7 + i) % len(pool)])
            out.append((time.perf_counter_ns() - t0) / 1e6)
        barrier.wait()

    threads = [threading.Thread(target=client, args=(k,), daemon=True) for k in range(n_clients)]
    for t in threads:
        t.start()
    barrier.wait()
    started = time.perf_counter()
    barrier.wait()
    wall = time.perf_counter() - started
    for t in threads:
        t.join()
    return [x for out in latencies for x in out], wall


def measure(args: argparse.Namespace, net: str, n_clients: int) -> dict[str, Any]:
    from hybrid_agent.executor import Executor, build_q_network, get_preset
    from hybrid_agent.serving.batching import ActBatcher

    preset, shape, n_actions, dtype = NETS[net]
    rng = np.random.default_rng(args.seed)
    if dtype == np.uint8:
        pool = [rng.integers(0, 256, size=shape, dtype=np.uint8) for _ in range(OBS_POOL)]
    else:
        pool = [rng.standard_normal(shape).astype(dtype) for _ in range(OBS_POOL)]
    network = build_q_network(get_preset(preset), shape, n_actions).eval()
    names = [f"A{i}" for i in range(n_actions)]
    executors = [
        Executor(networks={"default": network}, action_names=names, seed=args.seed + k)
        for k in range(n_clients)
    ]
    out: dict[str, Any] = {}

    lock = threading.Lock()

    def unbatched(k: int, obs: np.ndarray) -> None:
        with lock:
            executors[k].act(obs)

    sizes: list[int] = []
    batcher = ActBatcher(
        max_batch=args.max_batch,
        window_s=args.window_ms / 1000,
        on_batch=lambda size, _: sizes.append(size),
    )

    def batched(k: int, obs: np.ndarray) -> None:
        prepared = executors[k].prepare(obs)
        batcher.submit(
            executors[k], prepared.network, prepared.obs, lambda q: executors[k].decide(prepared, q)
        ).result()

    try:
        for side, one in (("unbatched", unbatched), ("batched", batched)):
            log(f"[act_batching] {net}, {n_clients} clients, {side}")
            latencies, wall = run_clients(n_clients, args.requests, one, pool)
            stats = describe(latencies)
            out[side] = {"rps": len(latencies) / wall, "p50": stats["median"], "p99": stats["p99"]}
    finally:
        batcher.close()
    out["batched"]["mean_batch"] = float(np.mean(sizes)) if sizes else None
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    warn_if_busy()
    set_threads(args.threads)
    rows, result = [], {}
    for net in args.nets:
        for n_clients in args.clients:
            case = measure(args, net, n_clients)
            ratio = case["batched"]["rps"] / case["unbatched"]["rps"]
            label = f"{net}_c{n_clients}"
            for side in ("unbatched", "batched"):
                stats = case[side]
                rows.append(
                    [label, side, stats["rps"], stats["p50"], stats["p99"], stats.get("mean_batch")]
                )
                result[f"{label}_{side}_rps"] = stats["rps"]
                result[f"{label}_{side}_p50_ms"] = stats["p50"]
                result[f"{label}_{side}_p99_ms"] = stats["p99"]
            result[f"{label}_mean_batch"] = case["batched"]["mean_batch"]
            result[f"{label}_ratio"] = ratio
    print_table(
        f"Act throughput, batched vs per-request Executor.act ({args.threads} torch threads, "
        f"max_batch {args.max_batch}, window {args.window_ms} ms, {args.requests} requests "
        "per client)",
        ["case", "side", "req/s", "p50 ms", "p99 ms", "mean batch"],
        rows,
    )
    emit_json(
        {
            **result,
            "requests_per_client": args.requests,
            "max_batch": args.max_batch,
            "window_ms": args.window_ms,
            **machine_info(args.threads),
        }
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
