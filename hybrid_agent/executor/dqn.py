"""`DQN`: the SB3-like training surface (learn / evaluate / predict / save / load).

The loop is CleanRL's, in `learn`: collect one env step (`Collector`: the agent step decides,
with the schedule's epsilon or temperature, under a `Strategist`'s strategy when `learn` is
given one), and every `train_freq` steps after `learning_starts` run `gradient_steps` updates
(`DQNUpdate.step`), then the target update when `target_update_interval` steps have passed;
evaluate, checkpoint (`resume.py`) and log (`RunLog`) on their schedules. The env is the
caller's `EnvSpec`: the DQN builds its training and evaluation envs from it. Evaluation runs on
envs of its own with its own RNG, so how often one evaluates never changes the training
trajectory: a run is a function of (config, env, seed) alone.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch

from hybrid_agent.contracts import RewardSpec, Strategy
from hybrid_agent.envs import EnvSpec, action_names
from hybrid_agent.executor.checkpoint import PathLike
from hybrid_agent.executor.collector import Collector
from hybrid_agent.executor.config import DQNConfig
from hybrid_agent.executor.evaluation import EpisodeResults, Evaluator, eval_epsilon
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.exploration import Exploration
from hybrid_agent.executor.networks import build_q_network
from hybrid_agent.executor.replay import Replay, make_replay
from hybrid_agent.executor.resume import load_dqn, save_dqn, write_periodic
from hybrid_agent.executor.run_log import RunLog, TrainProgress
from hybrid_agent.executor.strategist import Strategist
from hybrid_agent.executor.update import DQNUpdate
from hybrid_agent.executor.value_transform import ScoreUnits

__all__ = ["DQN", "TrainProgress"]

_EVAL_SEED_OFFSET = 1_000_003  # eval envs never share a seed with the training env


class DQN:
    """Deep Q-learning on the env of ``env``, acting through an `Executor` (`.executor`).

    ``env.reward_spec`` None: the config's `reward_spec`. The base env is the run's; a
    curriculum stage replaces it for a while (:meth:`set_stage`).
    """

    def __init__(
        self, *, config: DQNConfig, env: EnvSpec, seed: int = 0, run_dir: Path | None = None
    ) -> None:
        self.config = config
        self.seed = int(seed)
        reward_spec = env.reward_spec if env.reward_spec is not None else config.reward_spec
        self.base_env = self.env_spec = replace(env, reward_spec=reward_spec)
        if config.torch_threads is not None:
            torch.set_num_threads(config.torch_threads)
        torch.manual_seed(self.seed)
        acting_seed, replay_seed, env_seed = np.random.SeedSequence(self.seed).generate_state(3)
        train_env = self.env_spec.make(seed=self.seed)
        space = train_env.observation_space
        obs_shape = tuple(space.shape or ())
        if not isinstance(train_env.action_space, gym.spaces.Discrete):
            raise ValueError(f"env_id: {env.env_id} has no discrete action space; DQN needs one")
        n_actions = int(train_env.action_space.n)
        self.obs_dtype = np.dtype(space.dtype).name
        self.action_names = action_names(train_env)
        self.q_net = build_q_network(config, obs_shape, n_actions)
        target = build_q_network(config, obs_shape, n_actions)
        self.update = DQNUpdate(config=config, online=self.q_net, target=target)
        replay = make_replay(
            capacity=config.replay.buffer_size,
            obs_shape=obs_shape,
            obs_dtype=np.dtype(space.dtype),
            n_step=config.replay.n_step,
            gamma=config.optimisation.gamma,
            seed=int(replay_seed),
        )
        self.executor = Executor(
            networks={"default": self.q_net},
            action_names=self.action_names,
            seed=int(acting_seed),
            score_units=ScoreUnits.of(config, reward_spec),
        )
        self.collector = Collector(
            env=train_env,
            executor=self.executor,
            replay=replay,
            optimisation=config.optimisation,
            env_seed=int(env_seed),
        )
        self.evaluator = Evaluator(self.q_net, self.action_names)
        self.run_dir = run_dir
        self.log = RunLog(self.collector, run_dir)
        self.exploration_steps: int | None = None  # resolved by the first learn()
        self.epsilon_floor: float | None = None
        self.target_block = 0  # num_timesteps // target_update_interval at the last sync
        # The planner whose rules the guide margin taught this network (saved as the
        # checkpoint's `guided_by`); set by each `learn` with a strategist and the margin on.
        self.guided_by: str | None = None

    # -- what callers read ---------------------------------------------------------------------

    @property
    def env(self) -> gym.Env[Any, Any]:
        """The training env, built from `env_spec` (the base env's or a stage's)."""
        return self.collector.env

    @property
    def env_id(self) -> str:
        return self.env_spec.env_id

    @property
    def env_overrides(self) -> dict[str, Any]:
        return dict(self.env_spec.overrides)

    @property
    def reward_spec(self) -> RewardSpec | None:
        return self.env_spec.reward_spec

    @property
    def replay(self) -> Replay:
        return self.collector.replay

    @property
    def num_timesteps(self) -> int:
        return self.collector.steps

    @num_timesteps.setter
    def num_timesteps(self, value: int) -> None:
        self.collector.steps = int(value)

    @property
    def episodes(self) -> int:
        return self.collector.episodes

    @property
    def last_eval_returns(self) -> list[float] | None:
        return self.log.last_eval_returns

    @last_eval_returns.setter
    def last_eval_returns(self, value: list[float] | None) -> None:
        self.log.last_eval_returns = value

    # -- learning ------------------------------------------------------------------------------

    def learn(
        self,
        total_steps: int,
        *,
        callback: Callable[[TrainProgress], bool | None] | None = None,
        progress_bar: bool = False,
        strategist: Strategist | None = None,
    ) -> DQN:
        """Train for `total_steps` more env steps (counters continue across calls).

        `callback` runs after every env step; returning False stops training there.
        `strategist` plans each step: its `Strategy` is applied with the schedule's epsilon as
        `explore` (a strategy's own epsilon overrides it; random actions come from its allowed
        actions only); the transitions go to the replay as always. Without one, acting takes
        the lean path. The same strategist carries on across calls; `learn` does not close it.
        """
        if total_steps < 0:
            raise ValueError(f"total_steps: must be >= 0, got {total_steps}")
        if total_steps > 0:
            self._hear(strategist)
        if self.exploration_steps is None:
            self.exploration_steps = self.config.exploration_horizon(total_steps)
        exploration = Exploration.of(
            self.config.exploration, self.exploration_steps, self.epsilon_floor
        )
        schedule, collector, log = self.config.schedule, self.collector, self.log
        end = collector.steps + total_steps
        collector.attach(strategist)
        collector.start()
        log.start(end, progress_bar=progress_bar)
        while collector.steps < end:
            epsilon = exploration.epsilon(collector.steps)
            collector.collect(epsilon, exploration.temperature(collector.steps))
            step = collector.steps
            if step > schedule.learning_starts and step % schedule.train_freq == 0:
                self._train_round()
            if schedule.eval_every and step % schedule.eval_every == 0:
                log.evaluated(self._evaluate(schedule.eval_episodes, None, None))
            if schedule.checkpoint_every and step % schedule.checkpoint_every == 0:
                write_periodic(self)
            sps = log.sps()
            if step % schedule.log_every == 0:
                log.rollout(epsilon=epsilon, sps=sps, n_updates=self.update.n_updates)
            log.show(epsilon=epsilon, sps=sps)
            if callback is not None and callback(log.progress(epsilon=epsilon, sps=sps)) is False:
                break
        log.stop()
        return self

    def _train_round(self) -> None:
        schedule = self.config.schedule
        batch_size = self.config.optimisation.batch_size
        for _ in range(schedule.gradient_steps):
            self.log.updated(*self.update.step(self.replay.sample(batch_size)))
        block = self.num_timesteps // schedule.target_update_interval
        if block != self.target_block:
            self.update.update_target()
            self.target_block = block

    def _hear(self, strategist: Strategist | None) -> None:
        """What `learn`'s strategist means for the guide margin: whose rules it teaches, or
        (nothing in a run would show it) that it teaches nothing."""
        margin = self.config.optimisation.guide_margin
        if strategist is not None and margin > 0:
            self.guided_by = strategist.planner_name
        elif strategist is None and margin > 0:
            message = (
                f"guide_margin={margin} (no rule actions to learn from) will do nothing: "
                "learn() has no strategist: give it one, or a job a `strategy`"
            )
            warnings.warn(message, UserWarning, stacklevel=3)

    # -- curriculum stages ---------------------------------------------------------------------

    def set_stage(self, env: EnvSpec | None = None, *, epsilon: float | None = None) -> None:
        """Switch the training env to a curriculum stage's; weights, replay and counters stay.

        ``env`` None: the run's base env; its ``reward_spec`` None: the base's. ``epsilon`` is
        a floor on the schedule's epsilon for this stage (None: none). The running episode is
        abandoned (the replay closes it as truncated).
        """
        if epsilon is not None and not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon: must be in [0, 1], got {epsilon}")
        spec = env if env is not None else self.base_env
        if spec.env_id != self.env_id:
            raise ValueError(f"env_id: a stage of {self.env_id} trains on it, not {spec.env_id}")
        if spec.reward_spec is None:
            spec = replace(spec, reward_spec=self.base_env.reward_spec)
        self.collector.switch(spec.make(seed=self.seed))  # validates before anything is replaced
        self.env_spec = spec
        self.executor.score_units = ScoreUnits.of(self.config, spec.reward_spec)
        self.epsilon_floor = epsilon
        self.evaluator.close()

    # -- evaluation and prediction -------------------------------------------------------------

    def evaluate(
        self, n_episodes: int, *, epsilon: float | None = None, seed: int | None = None
    ) -> list[float]:
        """Raw game returns of `n_episodes` episodes on separate env instances.

        `epsilon` defaults to the config's `eval_epsilon` (0.05 on Atari, 0 otherwise); the
        envs are reset with seeds `seed, seed + 1, ...` (default derived from the run's seed),
        and exploration uses its own RNG: the training run is not perturbed.
        """
        return self._evaluate(n_episodes, epsilon, seed).returns

    def _evaluate(self, n_episodes: int, epsilon: float | None, seed: int | None) -> EpisodeResults:
        if epsilon is None:
            epsilon = eval_epsilon(self.config, self.env_id)
        base = self.seed + _EVAL_SEED_OFFSET if seed is None else int(seed)
        return self.evaluator.run(self.env_spec, n_episodes, epsilon=epsilon, seed=base)

    def predict(
        self, obs: npt.ArrayLike, strategy: Strategy | None = None, deterministic: bool = True
    ) -> int:
        """The executor's action for `obs` (epsilon = the config's final epsilon if not
        deterministic)."""
        explore = 0.0 if deterministic else self.config.exploration.exploration_final_eps
        return self.executor.act(obs, strategy, explore=explore).action

    # -- checkpoints ---------------------------------------------------------------------------

    def save(self, path: PathLike, *, include_state: bool = False) -> Path:
        """Write a checkpoint directory: weights + metadata, and with `include_state` the
        target network, optimizer, counters, RNG states and (per config) the replay."""
        return save_dqn(self, path, include_state=include_state)

    @classmethod
    def load(
        cls,
        path: PathLike,
        *,
        resume: bool = False,
        run_dir: Path | None = None,
        seed: int | None = None,
    ) -> DQN:
        """Rebuild a DQN from a checkpoint, its env from the metadata (env id, overrides,
        reward spec). With `resume`, also restore the optimizer, counters, RNG states and
        replay (when saved), so `learn` continues the run."""
        return load_dqn(cls, path, resume=resume, run_dir=run_dir, seed=seed)

    def close(self) -> None:
        """Close the envs and the metrics files."""
        self.collector.env.close()
        self.evaluator.close()
        self.log.close()
