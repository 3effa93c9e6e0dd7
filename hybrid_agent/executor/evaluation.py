"""Evaluation: run whole episodes on several envs in lockstep, one batched forward per step;
`Evaluator`, a training run's evaluation envs and how it plays them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from torch import nn

from hybrid_agent.contracts import Strategy
from hybrid_agent.envs import EnvSpec, env_family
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


class Evaluator:
    """A training run's evaluation: episodes of the network's greedy (or `epsilon`) play on
    envs of their own, built from the run's `EnvSpec` without its reward shaping (returns are
    raw game score anyway) and kept between evaluations; each evaluation acts with a fresh
    executor seeded by `seed`, so evaluating never draws from the training run's RNGs."""

    def __init__(self, network: nn.Module, action_names: Sequence[str]) -> None:
        self.network = network
        self.action_names = list(action_names)
        self._envs: list[gym.Env[Any, Any]] = []

    def run(self, env: EnvSpec, n_episodes: int, *, epsilon: float, seed: int) -> EpisodeResults:
        """`n_episodes` episodes of `env` (its overrides), reset with seeds `seed`, `seed + 1`
        and so on."""
        if n_episodes < 1:
            raise ValueError(f"n_episodes: must be >= 1, got {n_episodes}")
        unshaped = EnvSpec(env.env_id, env.overrides)
        while len(self._envs) < n_episodes:
            self._envs.append(unshaped.make())
        evaluator = Executor(
            networks={"default": self.network}, action_names=self.action_names, seed=seed
        )
        return play_episodes(
            evaluator,
            self._envs[:n_episodes],
            seeds=[seed + i for i in range(n_episodes)],
            epsilon=epsilon,
        )

    def close(self) -> None:
        """Close the envs (the next evaluation builds new ones: after a stage change)."""
        for env in self._envs:
            env.close()
        self._envs = []
