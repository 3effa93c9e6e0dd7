"""Where one DQN update's time goes, and whether `torch.compile` of the networks pays.

    python -m benchmarks.update_profile [--preset videopinball] [--threads 1] [--rounds 5]
        [--updates 8] [--no-compile] [--set KEY=VALUE ...]

`DQNUpdate.step` of the preset's networks on random batches (uint8 frames; the cost of an
update does not depend on the pixels), in one process:

- a `torch.profiler` table of the top ops by self CPU time over `--updates` updates, and the
  share of the convolutions and matrix products (what no overhead cut can shrink);
- each layer's cost on its own (forward, and forward + backward, batch as the update's, on
  the activations of random frames), and what they add up to: an update computes three
  forwards (the loss's, the target's and the Double-DQN chooser's) and one backward, SB3's DQN
  one forward less, so `sb3_arithmetic_ratio` = (2 forwards + backward) / (3 forwards +
  backward) is the share of our update's arithmetic that SB3's does (heads, loss and
  optimizer left out: they are a few per cent);
- an interleaved A/B of `eager` against `compiled` (both networks under `torch.compile`,
  inductor on CPU): `--rounds` rounds of `--updates` updates each side, medians, and the time of
  the compiled side's first update (compilation included).

Interleaving makes the ratio hold up on a busy machine; the milliseconds do not. The JSON last
line has the op shares, the layer costs and their sums, the medians, `compiled_ratio`
(compiled / eager ms, < 1 is faster) and `first_compiled_update_s`.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from benchmarks.common import (
    add_config_argument,
    add_threads_argument,
    emit_json,
    log,
    machine_info,
    our_config,
    positive_int,
    print_table,
    set_threads,
)

# Ops whose cost is arithmetic (what a faster kernel or fewer FLOPs, not less overhead, cuts).
COMPUTE_OPS = ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::addmm", "aten::mm")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.update_profile", description=__doc__.splitlines()[0]
    )
    p.add_argument("--preset", default="videopinball")
    p.add_argument("--batch-size", type=positive_int, default=None, help="default: the preset's")
    p.add_argument("--rounds", type=positive_int, default=5)
    p.add_argument("--updates", type=positive_int, default=8, help="updates per round")
    p.add_argument("--no-compile", action="store_true", help="profile only")
    add_threads_argument(p, default=1)
    add_config_argument(p)
    return p.parse_args(argv)


def _update(config: Any, obs_shape: tuple[int, ...], n_actions: int) -> Any:
    import torch

    from hybrid_agent.executor.networks import build_q_network
    from hybrid_agent.executor.update import DQNUpdate

    torch.manual_seed(0)
    online = build_q_network(config, obs_shape, n_actions)
    target = build_q_network(config, obs_shape, n_actions)
    return DQNUpdate(config=config, online=online, target=target)


def _batches(config: Any, obs_shape: tuple[int, ...], n_actions: int, n: int) -> list[Any]:
    from hybrid_agent.executor.replay import ReplaySample

    rng = np.random.default_rng(0)
    b = config.optimisation.batch_size
    frames = (b, *obs_shape)
    return [
        ReplaySample(
            obs=rng.integers(0, 256, frames, dtype=np.uint8),
            actions=rng.integers(0, n_actions, b),
            returns=rng.random(b, dtype=np.float32),
            next_obs=rng.integers(0, 256, frames, dtype=np.uint8),
            discounts=np.full(b, config.optimisation.gamma**config.replay.n_step, np.float32),
            indices=np.arange(b),
        )
        for _ in range(n)
    ]


def _ms_per_update(update: Any, batches: list[Any]) -> float:
    start = time.perf_counter()
    for batch in batches:
        update.step(batch)
    return (time.perf_counter() - start) / len(batches) * 1e3


def profile_ops(update: Any, batches: list[Any]) -> list[dict[str, Any]]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches:
            update.step(batch)
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events)
    events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    return [{"op": e.key, "share": e.self_cpu_time_total / total, "calls": e.count} for e in events]


def _ms_per_call(fn: Any, calls: int, rounds: int = 3) -> float:
    """Best of `rounds` means over `calls` calls (after 3 warm-up calls): the layer's cost
    with the least interference from the rest of the machine."""
    for _ in range(3):
        fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls * 1e3)
    return best


def layer_costs(network: Any, batch_size: int, *, mixed: bool, calls: int) -> list[dict[str, Any]]:
    """ms of each convolution and hidden layer of `network`: forward alone, and forward +
    backward (weight gradients; the input's gradient too, except for the first layer, whose
    input is the frames), at `batch_size`, in the precision the update computes it in (the
    torso under bf16 autocast when the network has it, the hidden layers under `mixed`)."""
    import torch
    from torch import nn

    frames = torch.randint(0, 256, (batch_size, *network.obs_shape), dtype=torch.uint8)
    x = network._scaled(frames)
    stages = [(m, network.bf16) for m in network.torso] + [(m, mixed) for m in network.body]
    rows: list[dict[str, Any]] = []
    for module, bf16 in stages:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            if isinstance(module, (nn.Conv2d, nn.Linear)):
                inp = x.detach().requires_grad_(bool(rows))

                def forward(module: Any = module, inp: Any = inp) -> Any:
                    with torch.no_grad():
                        return module(inp)

                def forward_backward(module: Any = module, inp: Any = inp) -> None:
                    # Fresh gradients, as the update's zero_grad(set_to_none=True) leaves them:
                    # accumulating into old ones would add a pass over the weights per call.
                    module.zero_grad(set_to_none=True)
                    inp.grad = None
                    module(inp).float().sum().backward()

                fwd = _ms_per_call(forward, calls)
                both = _ms_per_call(forward_backward, calls)
                name = f"{type(module).__name__} {tuple(module.weight.shape)}"
                rows.append({"layer": name, "forward_ms": fwd, "forward_backward_ms": both})
            with torch.no_grad():
                x = module(x)
    return rows


def arithmetic(rows: list[dict[str, Any]]) -> dict[str, float]:
    """One forward, one backward, and our update's and SB3's sums of them."""
    forward = sum(r["forward_ms"] for r in rows)
    backward = sum(r["forward_backward_ms"] - r["forward_ms"] for r in rows)
    ours, sb3 = 3 * forward + backward, 2 * forward + backward
    return {
        "forward_ms": forward,
        "backward_ms": backward,
        "ours_layers_ms": ours,
        "sb3_layers_ms": sb3,
        "sb3_arithmetic_ratio": sb3 / ours,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    set_threads(args.threads)
    import torch

    from hybrid_agent.executor.config import bf16_enabled

    fixed = {} if args.batch_size is None else {"batch_size": args.batch_size}
    config = our_config(args.preset, args.set, **fixed)
    batch_size = config.optimisation.batch_size
    if config.network.kind != "nature_cnn":
        raise SystemExit(f"--preset {args.preset}: this profiles the Atari CNN's update")
    obs_shape, n_actions = (4, 84, 84), 6
    batches = _batches(config, obs_shape, n_actions, args.updates)
    eager = _update(config, obs_shape, n_actions)
    for batch in batches[:3]:  # kernel selection and allocator warm-up
        eager.step(batch)
    ops = profile_ops(eager, batches)
    compute = sum(o["share"] for o in ops if o["op"] in COMPUTE_OPS)
    print_table(
        f"top ops of {args.updates} updates ({args.preset}, batch {batch_size}, "
        f"bf16 {bf16_enabled(config)}, {args.threads} thread(s))",
        ["op", "self CPU share", "calls"],
        [[o["op"], f"{o['share']:.1%}", o["calls"]] for o in ops[:12]],
    )
    print(f"convolutions + matrix products: {compute:.1%} of self CPU time")
    layers = layer_costs(
        eager.online, batch_size, mixed=eager.mixed_precision, calls=args.updates * 3
    )
    sums = arithmetic(layers)
    print_table(
        f"each layer alone (batch {batch_size})",
        ["layer", "forward ms", "forward + backward ms"],
        [
            [r["layer"], round(r["forward_ms"], 2), round(r["forward_backward_ms"], 2)]
            for r in layers
        ],
    )
    print(
        f"one forward {sums['forward_ms']:.2f} ms, one backward {sums['backward_ms']:.2f} ms: "
        f"our update's layers (3 forwards + backward) {sums['ours_layers_ms']:.1f} ms, "
        f"SB3's (2 forwards + backward) {sums['sb3_layers_ms']:.1f} ms = "
        f"{sums['sb3_arithmetic_ratio']:.2f} of ours"
    )

    result: dict[str, Any] = {
        "benchmark": "update_profile",
        **machine_info(args.threads),
        "preset": args.preset,
        "batch_size": batch_size,
        "bf16": bf16_enabled(config),
        "config_overrides": list(args.set),
        "top_ops": ops[:12],
        "compute_share": compute,
        "layers": layers,
        **sums,
    }
    if not args.no_compile:
        compiled = _update(config, obs_shape, n_actions)
        compiled.online = torch.compile(compiled.online)
        compiled.target = torch.compile(compiled.target)
        log("[update_profile] compiling (the first compiled update) ...")
        start = time.perf_counter()
        compiled.step(batches[0])
        first_s = time.perf_counter() - start
        for batch in batches[:3]:
            compiled.step(batch)
        sides = {"eager": eager, "compiled": compiled}
        times: dict[str, list[float]] = {k: [] for k in sides}
        for _ in range(args.rounds):
            for name, update in sides.items():
                times[name].append(_ms_per_update(update, batches))
        medians = {k: statistics.median(v) for k, v in times.items()}
        print_table(
            "ms per update (interleaved rounds)",
            ["side", "median ms", "rounds"],
            [[k, round(medians[k], 2), [round(x, 1) for x in times[k]]] for k in sides],
        )
        result.update(
            eager_ms=medians["eager"],
            compiled_ms=medians["compiled"],
            compiled_ratio=medians["compiled"] / medians["eager"],
            first_compiled_update_s=first_s,
        )
    emit_json(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
