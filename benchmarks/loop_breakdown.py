"""Where one training env step's time goes: env step, act, replay write, sample and update.

    python -m benchmarks.loop_breakdown [--preset videopinball] [--threads 2] [--steps 2000]
        [--updates 40] [--set KEY=VALUE ...]

The parts of `DQN.learn`'s loop, each timed alone on the preset's own objects (a `DQN` built
for the preset's env with its env overrides, so the same wrappers, replay and update):

- `env_step_ms`: `env.step` of a uniformly random action (resets included), over `--steps`;
- `act_ms`: `Executor.select` of one observation, greedy (one forward of batch 1);
- `replay_add_ms`: `replay.add` of the transitions just collected;
- `sample_ms`: `replay.sample(batch_size)` (frame stacks rebuilt, n-step returns summed);
- `update_ms`: `DQNUpdate.step` of one such sample (forward, backward, optimizer step).

`bound_sps` = 1000 / (env + act + add + (sample + update) * gradient_steps / train_freq): the
SPS of a loop that did only these, one after the other, on the same threads. The shares say
which part a change must cut; on a busy machine the milliseconds rise, the shares less so. The
JSON last line has every figure and the machine.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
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


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.loop_breakdown", description=__doc__.splitlines()[0]
    )
    p.add_argument("--preset", default="videopinball")
    p.add_argument("--steps", type=positive_int, default=2000, help="env steps timed")
    p.add_argument("--updates", type=positive_int, default=40, help="samples and updates timed")
    p.add_argument("--seed", type=int, default=0)
    add_threads_argument(p, default=2)
    add_config_argument(p)
    return p.parse_args(argv)


def _ms(calls: int, run: Callable[[int], None]) -> float:
    start = time.perf_counter()
    for i in range(calls):
        run(i)
    return (time.perf_counter() - start) / calls * 1e3


def measure(args: argparse.Namespace) -> dict[str, Any]:
    from hybrid_agent.envs import EnvSpec
    from hybrid_agent.executor import DQN
    from hybrid_agent.executor.config import PRESET_ENV_OVERRIDES, PRESET_ENVS

    config = our_config(args.preset, args.set)
    env_spec = EnvSpec(PRESET_ENVS[args.preset], PRESET_ENV_OVERRIDES.get(args.preset, {}))
    dqn = DQN(config=config, env=env_spec, seed=args.seed)
    env, rng = dqn.env, np.random.default_rng(args.seed)
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    obs, _ = env.reset(seed=args.seed)
    transitions: list[tuple[Any, ...]] = []

    def env_step(_: int) -> None:
        nonlocal obs
        action = int(rng.integers(n_actions))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        transitions.append((obs, action, float(reward), next_obs, terminated, truncated))
        obs = env.reset()[0] if terminated or truncated else next_obs

    log(f"[loop_breakdown] {args.steps} env steps ...")
    env_ms = _ms(args.steps, env_step)
    observations = [t[0] for t in transitions]
    act_ms = _ms(len(observations), lambda i: dqn.executor.select(observations[i], epsilon=0.0)[0])
    replay = dqn.replay
    add_ms = _ms(len(transitions), lambda i: replay.add(*transitions[i]))
    batch = config.optimisation.batch_size
    samples: list[Any] = []
    sample_ms = _ms(args.updates, lambda _: samples.append(replay.sample(batch)))
    dqn.update.step(samples[0])  # the first update sets up kernels: not timed
    update_ms = _ms(args.updates, lambda i: dqn.update.step(samples[i]))
    env.close()
    per_env_step = {
        "env_step_ms": env_ms,
        "act_ms": act_ms,
        "replay_add_ms": add_ms,
        "sample_ms": sample_ms * config.schedule.gradient_steps / config.schedule.train_freq,
        "update_ms": update_ms * config.schedule.gradient_steps / config.schedule.train_freq,
    }
    total = sum(per_env_step.values())
    return {
        "env_step_ms": env_ms,
        "act_ms": act_ms,
        "replay_add_ms": add_ms,
        "sample_ms": sample_ms,
        "update_ms": update_ms,
        "train_freq": config.schedule.train_freq,
        "gradient_steps": config.schedule.gradient_steps,
        "batch_size": batch,
        "shares": {k: v / total for k, v in per_env_step.items()},
        "bound_sps": 1000.0 / total,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    set_threads(args.threads)
    result = measure(args)
    shares = result["shares"]
    per_round = result["gradient_steps"] / result["train_freq"]  # updates per env step
    print_table(
        f"one training env step of the {args.preset!r} preset, by part "
        f"(train_freq {result['train_freq']}, batch {result['batch_size']})",
        ["part", "ms per call", "ms per env step", "share"],
        [
            [label, result[name], result[name] * factor, shares[name]]
            for label, name, factor in (
                ("env step", "env_step_ms", 1.0),
                ("act (batch 1)", "act_ms", 1.0),
                ("replay add", "replay_add_ms", 1.0),
                ("replay sample", "sample_ms", per_round),
                ("update", "update_ms", per_round),
            )
        ],
    )
    print(f"bound_sps {result['bound_sps']:.1f} (these parts alone, one after the other)")
    emit_json(
        {
            "benchmark": "loop_breakdown",
            "machine": machine_info(threads=args.threads),
            "preset": args.preset,
            "set": args.set,
            **result,
        }
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
