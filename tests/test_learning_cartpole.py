"""The cartpole preset learns: eval mean >= 475 over 20 greedy episodes within 50k steps.

Deterministic: one torch thread (the preset's), seeded networks, replay, exploration and envs,
and evaluation on its own envs and RNG, so how often we evaluate never changes the run.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from hybrid_agent.envs import EnvSpec, make_env
from hybrid_agent.executor import DQN, TrainProgress, get_preset, load_executor, play_episodes
from hybrid_agent.executor.metrics import read_metrics

SEED = 0
SOLVED = 475.0
BUDGET = 50_000


@pytest.mark.slow
def test_cartpole_preset_solves_within_budget(tmp_path: Path) -> None:
    config = get_preset("cartpole")
    dqn = DQN(config=config, env=EnvSpec("CartPole-v1"), seed=SEED, run_dir=tmp_path)
    solved_at: list[int] = []

    def stop_when_solved(progress: TrainProgress) -> bool:
        mean = progress.last_eval_mean
        if progress.step % config.schedule.eval_every == 0 and mean is not None and mean >= SOLVED:
            solved_at.append(progress.step)
            return False
        return True

    dqn.learn(BUDGET, callback=stop_when_solved)
    assert solved_at, f"not solved in {BUDGET} steps; last eval {dqn.last_eval_returns}"
    evals = [r["eval/mean_reward"] for r in read_metrics(tmp_path) if "eval/mean_reward" in r]
    assert evals[-1] >= SOLVED and len(evals) == solved_at[0] // config.schedule.eval_every
    assert dqn.last_eval_returns is not None and len(dqn.last_eval_returns) == 20


def test_shipped_cartpole_model_balances() -> None:
    path = Path(str(resources.files("hybrid_agent") / "assets" / "models" / "cartpole-dqn"))
    executor, meta = load_executor(path)
    assert meta.env_id == "CartPole-v1" and meta.metrics["last_eval_mean"] >= SOLVED
    assert {p.name for p in path.iterdir()} == {"model.safetensors", "meta.json"}
    envs = [make_env("CartPole-v1") for _ in range(20)]
    results = play_episodes(executor, envs, seeds=list(range(100, 120)), epsilon=0.0)
    assert np.mean(results.returns) >= SOLVED
