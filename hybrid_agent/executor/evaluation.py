"""Evaluation: run whole episodes on several envs in lockstep, one batched forward per step;
`Evaluator`, a training run's evaluation envs and how it plays them; `evaluate_policy`, SB3's
``(mean_reward, std_reward)`` of a model on an env."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from torch import nn

from hybrid_agent.contracts import Strategy
from hybrid_agent.envs import EnvSpec, env_family
from hybrid_agent.executor.config import DQNConfig
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.inputs import EnvLike, id_spec, spec_of_env

if TYPE_CHECKING:
    from hybrid_agent.executor.dqn import DQN


@dataclass(frozen=True)
class EpisodeResults:
    """Raw game returns (`info["raw_reward"]` summed, never shaped) and lengths, per episode."""

    returns: list[float]
    lengths: list[int]

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))


_EVAL_SEED_OFFSET = 1_000_003  # eval envs never share a seed with the training env


def eval_seed(run_seed: int, seed: int | None) -> int:
    """The first evaluation env's seed: ``seed``, or (None) one the training env never gets."""
    return run_seed + _EVAL_SEED_OFFSET if seed is None else int(seed)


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
        unshaped = replace(env, reward_spec=None)  # an EnvSpec or a GymEnvSpec alike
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


def evaluate_policy(
    model: DQN,
    env: EnvLike,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    *,
    seed: int | None = None,
) -> tuple[float, float]:
    """``(mean_reward, std_reward)`` of ``model`` over ``n_eval_episodes`` episodes of ``env``:
    raw game score, as Stable-Baselines3's ``evaluate_policy`` returns it.

    ``env``: an env id (the presets file's env overrides, as `DQN` builds it), an `EnvSpec`
    (``n_eval_episodes`` instances of it, played in lockstep, unshaped) or a Gymnasium env
    object (its episodes one after another, on it). Episode ``i`` is reset with seed
    ``seed + i`` (``seed`` None: the model's seed plus the offset `DQN.evaluate` uses); not
    ``deterministic``, actions are random with the config's final exploration epsilon. The
    model's own RNGs are not touched.
    """
    if n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes: must be >= 1, got {n_eval_episodes}")
    base = eval_seed(model.seed, seed)
    seeds = [base + i for i in range(n_eval_episodes)]
    epsilon = 0.0 if deterministic else model.config.exploration.exploration_final_eps
    executor = Executor(
        networks={"default": model.q_net}, action_names=model.action_names, seed=base
    )
    if isinstance(env, gym.Env):
        spec_of_env(env)  # the spaces DQN needs, checked with the same message
        runs = [play_episodes(executor, [env], seeds=[s], epsilon=epsilon) for s in seeds]
        returns = [r for run in runs for r in run.returns]
    else:
        spec = id_spec(env) if isinstance(env, str) else replace(env, reward_spec=None)
        envs = [spec.make() for _ in seeds]
        try:
            returns = play_episodes(executor, envs, seeds=seeds, epsilon=epsilon).returns
        finally:
            for made in envs:
                made.close()
    return float(np.mean(returns)), float(np.std(returns))
