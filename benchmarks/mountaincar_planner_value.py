"""What the rules planner's reward shaping and curriculum are worth on MountainCar-v0.

Three arms, same DQN config, same step budget, same seeds; each run is a real training job
(store, curriculum runner, checkpoints) run in this process:

- ``raw``: the game's own reward (-1 per step until the flag or the 200-step cap);
- ``shaping``: the rules planner's reward spec (potential-based shaping on position);
- ``curriculum``: the rules planner's curriculum (shaped + more exploration, less shaping,
  then raw), revised between stages from a failure analysis.

Each final executor is measured on the RAW return over ``--eval-episodes`` greedy episodes
with fixed start states (seeds 50_000 + i), the same for every arm::

    python -m benchmarks.mountaincar_planner_value --steps 30000 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.common import (
    describe,
    emit_json,
    log,
    machine_info,
    print_table,
    run_job_here,
    set_threads,
)

ARMS: dict[str, dict[str, Any]] = {
    "raw": {"kind": "train"},
    "shaping": {"kind": "train", "reward": "planner"},
    "curriculum": {"kind": "curriculum", "curriculum": "planner"},
}
# RL-Zoo's MountainCar-v0 DQN hyperparameters (its budget is 120k steps).
CONFIG = {
    "learning_rate": 4e-3,
    "batch_size": 128,
    "buffer_size": 10_000,
    "learning_starts": 1_000,
    "gamma": 0.98,
    "target_update_interval": 600,
    "train_freq": 16,
    "gradient_steps": 8,
    "exploration_steps": None,
    "exploration_fraction": 0.2,
    "exploration_final_eps": 0.07,
    "hidden_sizes": [256, 256],
}
EVAL_SEED = 50_000


def run_arm(arm: str, seed: int, steps: int, eval_episodes: int, root: Path) -> dict[str, Any]:
    from hybrid_agent.config import get_settings
    from hybrid_agent.executor.dqn import DQN
    from hybrid_agent.store import open_store
    from hybrid_agent.training.spec import JobSpec

    settings = get_settings(data_dir=root / f"{arm}-{seed}", torch_threads=1)
    store = open_store(settings)
    spec = JobSpec.model_validate(
        {
            **ARMS[arm],
            "env_id": "MountainCar-v0",
            "preset": "cartpole",
            "config": CONFIG,
            "total_steps": steps,
            "seed": seed,
            "eval": {"every_steps": max(1_000, steps // 10), "episodes": 5},
            "model_name": f"{arm}-{seed}",
        }
    )
    try:
        _, model, seconds = run_job_here(store, settings, spec)
    except RuntimeError as e:
        raise RuntimeError(f"{arm} seed {seed}: {e}") from None
    dqn = DQN.load(model)
    returns = dqn.evaluate(eval_episodes, epsilon=0.0, seed=EVAL_SEED)
    dqn.close()
    store.close()
    reached = sum(r > -200 for r in returns)
    mean = sum(returns) / len(returns)
    log(
        f"{arm:>10} seed {seed}: raw return {mean:8.1f}, "
        f"flag reached {reached}/{len(returns)}, {seconds:.0f} s"
    )
    return {"arm": arm, "seed": seed, "returns": returns, "reached": reached, "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30_000, help="env steps per run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-episodes", type=int, default=30)
    parser.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS))
    args = parser.parse_args()
    set_threads(1)
    runs = []
    with tempfile.TemporaryDirectory(prefix="mc-planner-value-") as tmp:
        for seed in args.seeds:
            for arm in args.arms:
                runs.append(run_arm(arm, seed, args.steps, args.eval_episodes, Path(tmp)))
    summary = {}
    rows = []
    for arm in args.arms:
        mine = [r for r in runs if r["arm"] == arm]
        per_seed = [sum(r["returns"]) / len(r["returns"]) for r in mine]
        stats = describe([x for r in mine for x in r["returns"]])
        reached = sum(r["reached"] for r in mine)
        episodes = sum(len(r["returns"]) for r in mine)
        summary[arm] = {"per_seed_mean": per_seed, "episodes": stats, "reached": reached}
        rows.append([arm, stats["mean"], *per_seed, f"{reached}/{episodes}"])
    headers = ["arm", "mean", *[f"seed {s}" for s in args.seeds], "flag reached"]
    print_table(
        f"MountainCar-v0 raw eval return after {args.steps:,} steps "
        f"({args.eval_episodes} greedy episodes per seed; -200 = never reached the flag)",
        headers,
        rows,
    )
    emit_json(
        {
            "benchmark": "mountaincar_planner_value",
            "steps": args.steps,
            "seeds": args.seeds,
            "eval_episodes": args.eval_episodes,
            "config": CONFIG,
            "arms": summary,
            "machine": machine_info(threads=1),
        }
    )


if __name__ == "__main__":
    main()
