"""Evaluation: run whole episodes on several envs in lockstep, one batched forward per step."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import Strategy
from hybrid_agent.envs import env_family
from hybrid_agent.executor.config import DQNConfig
from hybrid_agent.executor.executor import Executor


@dataclass(frozen=True)
class EpisodeResults:
    """Raw game returns (`info["raw_reward"]` summed, never shaped) and lengths, per episode."""

    returns: list[float]
    lengths: list[int]

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))


def eval_epsilon(config: DQNConfig, env_id: str) -> float:
    """The config's `schedule.eval_epsilon`, or the usual default: 0.05 on Atari, greedy
    elsewhere."""
    if config.schedule.eval_epsilon is not None:
        return config.schedule.eval_epsilon
    return 0.05 if env_family(env_id) == "atari" else 0.0


def play_episodes(
    executor: Executor,
    envs: Sequence[gym.Env[Any, Any]],
    *,
    seeds: Sequence[int],
    epsilon: float = 0.0,
    strategy: Strategy | None = None,
) -> EpisodeResults:
    """One episode on each env (env i reset with `seeds[i]`), all stepped in lockstep.

    Episodes that end drop out of the batch; the rest keep stepping. Exploration draws come
    from `executor`'s RNG, so a freshly seeded executor makes the whole evaluation repeatable.
    """
    if len(seeds) != len(envs):
        raise ValueError(f"seeds: need one per env ({len(envs)}), got {len(seeds)}")
    observations = [env.reset(seed=int(seed))[0] for env, seed in zip(envs, seeds, strict=True)]
    returns = [0.0] * len(envs)
    lengths = [0] * len(envs)
    active = list(range(len(envs)))
    while active:
        actions, _ = executor.act_batch(
            np.stack([observations[i] for i in active]), strategy, explore=epsilon
        )
        still = []
        for i, action in zip(active, actions.tolist(), strict=True):
            obs, reward, terminated, truncated, info = envs[i].step(action)
            returns[i] += float(info.get("raw_reward", reward))
            lengths[i] += 1
            observations[i] = obs
            if not (terminated or truncated):
                still.append(i)
        active = still
    return EpisodeResults(returns=returns, lengths=lengths)
