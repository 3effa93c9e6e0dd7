"""`DQN`: the SB3-like training surface (learn / evaluate / predict / save / load).

The loop is CleanRL's, in `learn`: collect one env step (`Collector`: the agent step decides,
with the schedule's epsilon or temperature, under a `Strategist`'s strategy when `learn` is
given one), and every `train_freq` steps after `learning_starts` run `gradient_steps` updates
(`DQNUpdate.step`; with prioritized replay each batch's new errors then set its priorities),
then the target update when `target_update_interval` steps have passed;
evaluate, checkpoint (`resume.py`) and log (`RunLog`) on their schedules. The env is an id, an
`EnvSpec` or a Gymnasium env object (`inputs.py`); the DQN builds its evaluation envs (and, but
for an env object, its training env) from it. Evaluation runs on envs of its own with its own
RNG, so how often one evaluates never changes the training trajectory: a run is a function of
(config, env, seed) alone. With ``schedule.n_envs`` > 1 a collection is a step of N envs at once
(`VectorCollector`, `vector.py`: one forward for all, no strategist) into one replay stream per
env (`StreamReplay`, `streams.py`), and each schedule fires for every env step it passed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch

from hybrid_agent.contracts import RewardSpec, Strategy
from hybrid_agent.envs import EnvSpec
from hybrid_agent.executor.checkpoint import PathLike
from hybrid_agent.executor.collector import Collecting, Collector
from hybrid_agent.executor.device import resolve_device
from hybrid_agent.executor.evaluation import EpisodeResults, Evaluator, eval_epsilon, eval_seed
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.exploration import Exploration
from hybrid_agent.executor.inputs import ConfigLike, EnvLike, GymEnvSpec, resolve, spaces_of
from hybrid_agent.executor.networks import build_q_network
from hybrid_agent.executor.replay import PriorityParams, Replay, make_replay
from hybrid_agent.executor.resume import load_dqn, save_dqn, write_best, write_periodic
from hybrid_agent.executor.run_log import RunLog, TrainProgress
from hybrid_agent.executor.strategist import Strategist, teacher
from hybrid_agent.executor.streams import StreamReplay
from hybrid_agent.executor.update import DQNUpdate
from hybrid_agent.executor.vector import ONE_ENV_ONLY, VectorCollector

__all__ = ["DQN", "TrainProgress"]


class DQN:
    """Deep Q-learning on ``env`` through an `Executor` (`.executor`): ``DQN("cartpole",
    "CartPole-v1")`` and ``DQN(config=cfg, env=EnvSpec(...))`` are one call (SB3's shape).

    ``config``: a `DQNConfig`, a preset name, or ``"auto"``/None (the env id's preset). ``env``:
    an env id (`make_env`, with the preset's env overrides), an `EnvSpec`, or a Gymnasium env
    (Discrete actions, Box observations; trained on as it is, evaluated on
    ``gymnasium.make(env.spec)``); `inputs.py`. ``reward_spec`` None: the config's. A stage
    replaces the base env for a while (:meth:`set_stage`). With a ``run_dir``, an evaluation
    (``schedule.eval_every``) with the best mean so far is saved as ``run_dir/best/`` (weights
    + meta, ``metrics`` with ``best_eval_mean`` and ``best_eval_step``; no resume state).
    ``device``: where the networks and the update run, `resolve_device`'s ``"auto"`` (CUDA
    device 0 when there is one, else the CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; a CUDA
    device this machine lacks is a `DeviceError` here, before anything is built.
    """

    def __init__(
        self,
        config: ConfigLike,
        env: EnvLike,
        *,
        seed: int = 0,
        run_dir: PathLike | None = None,
        device: str | torch.device = "auto",
    ) -> None:
        # First of all: a device this machine lacks is one clear DeviceError, before any env.
        self._device = resolve_device(device)
        config, env, given = resolve(config, env, seed=int(seed))
        self.config = config
        self.seed = int(seed)
        reward_spec = env.reward_spec if env.reward_spec is not None else config.reward_spec
        self.base_env = self.env_spec = replace(env, reward_spec=reward_spec)
        if config.torch_threads is not None:
            torch.set_num_threads(config.torch_threads)
        torch.manual_seed(self.seed)
        acting_seed, replay_seed, env_seed = np.random.SeedSequence(self.seed).generate_state(3)
        train_env = given if given is not None else self.env_spec.make(seed=self.seed)
        obs_shape, n_actions, self.obs_dtype, self.action_names = spaces_of(train_env, env.env_id)
        self.q_net = build_q_network(config, obs_shape, n_actions, device=self._device)
        target = build_q_network(config, obs_shape, n_actions, device=self._device)
        self.update = DQNUpdate(
            config=config, online=self.q_net, target=target, device=self._device
        )
        cfg = config.replay
        priority = PriorityParams(cfg.priority_alpha, cfg.priority_eps) if cfg.prioritized else None
        replay_args: dict[str, Any] = {
            "capacity": config.replay.buffer_size,
            "obs_shape": obs_shape,
            "obs_dtype": np.dtype(self.obs_dtype),
            "n_step": config.replay.n_step,
            "gamma": config.optimisation.gamma,
            "seed": int(replay_seed),
            "priority": priority,
        }
        n_envs = config.schedule.n_envs  # > 1: a stream of the replay per env (streams.py)
        replay = (
            make_replay(**replay_args)
            if n_envs == 1
            else StreamReplay.create(n_streams=n_envs, **replay_args)
        )
        self.executor = Executor(
            networks={"default": self.q_net},
            action_names=self.action_names,
            seed=int(acting_seed),
        )
        self.collector: Collecting
        if isinstance(replay, StreamReplay):  # schedule.n_envs > 1: one forward acts for all
            self.collector = VectorCollector(
                envs=self._train_envs(self.env_spec, train_env),
                executor=self.executor,
                replay=replay,
                optimisation=config.optimisation,
                env_seed=int(env_seed),
            )
        else:
            self.collector = Collector(
                env=train_env,
                executor=self.executor,
                replay=replay,
                optimisation=config.optimisation,
                env_seed=int(env_seed),
            )
        self.evaluator = Evaluator(self.q_net, self.action_names)
        self.run_dir = run_dir = Path(run_dir) if run_dir is not None else None
        self.log = RunLog(self.collector, run_dir)
        self.exploration_steps: int | None = None  # resolved by the first learn()
        # Env step at which prioritized replay's beta reaches 1: the end of the first learn()
        # (None: not resolved yet, or uniform replay).
        self.priority_horizon: int | None = None
        self.epsilon_floor: float | None = None
        self.target_block = 0  # num_timesteps // target_update_interval at the last sync
        self.guided_by: str | None = None  # whose rules the guide margin taught (`learn`)
        self.best_eval: tuple[int, float] | None = None  # (step, mean) of run_dir/best/

    # -- what callers read ---------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        """Where the networks and the update run (`resolve_device` of the ``device`` given)."""
        return self._device

    @property
    def env(self) -> gym.Env[Any, Any]:
        """The training env, built from `env_spec` (the base env's or a stage's); with
        ``schedule.n_envs`` > 1, the `gymnasium.vector.SyncVectorEnv` of the N envs."""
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
        total_timesteps: int,
        *,
        callback: Callable[[TrainProgress], bool | None] | None = None,
        progress_bar: bool = False,
        strategist: Strategist | None = None,
    ) -> DQN:
        """Train for `total_timesteps` more env steps (counters continue across calls).

        `callback` runs after every env step; returning False stops training there.
        `strategist` plans each step: its `Strategy` is applied with the schedule's epsilon as
        `explore` (a strategy's own epsilon overrides it; random actions come from its allowed
        actions only); the transitions go to the replay as always. Without one, acting takes
        the lean path. The same strategist carries on across calls; `learn` does not close it.

        With ``schedule.n_envs`` > 1 one collection is a step of each of the N envs (N env
        steps, one forward), and the callback runs after each; every schedule (updates, target
        syncs, evaluations, checkpoints, logs) fires as if checked at every env step, and the
        run may end up to N - 1 steps past `total_timesteps` (as SB3's). A strategist needs
        ``n_envs`` = 1 (ValueError).
        """
        if total_timesteps < 0:
            raise ValueError(f"total_timesteps: must be >= 0, got {total_timesteps}")
        if strategist is not None and self.config.schedule.n_envs > 1:
            raise ValueError(f"{ONE_ENV_ONLY}; this run has n_envs={self.config.schedule.n_envs}")
        if total_timesteps > 0:  # whose rules the guide margin teaches (warns: nobody's)
            margin = self.config.optimisation.guide_margin
            self.guided_by = teacher(margin, strategist, self.guided_by)
        if self.exploration_steps is None:
            self.exploration_steps = self.config.exploration_horizon(total_timesteps)
        if self.config.replay.prioritized and self.priority_horizon is None:
            self.priority_horizon = max(1, self.num_timesteps + total_timesteps)
        exploration = Exploration.of(
            self.config.exploration, self.exploration_steps, self.epsilon_floor
        )
        schedule, collector, log = self.config.schedule, self.collector, self.log
        end = collector.steps + total_timesteps
        collector.attach(strategist)
        collector.start()
        log.start(end, progress_bar=progress_bar)
        while collector.steps < end:
            epsilon = exploration.epsilon(collector.steps)
            before = collector.steps
            collector.collect(epsilon, exploration.temperature(collector.steps))
            step = collector.steps
            # What fires at env step s (s > learning_starts and s % train_freq == 0, ...) fires
            # for each s this collection passed: one s with one env, up to n_envs with N.
            for due in _multiples(max(before, schedule.learning_starts), step, schedule.train_freq):
                self._train_round(due)
            if schedule.eval_every and _passes(before, step, schedule.eval_every):
                log.evaluated(self._evaluate(schedule.eval_episodes, None, None))
                write_best(self)
            if schedule.checkpoint_every and _passes(before, step, schedule.checkpoint_every):
                write_periodic(self)
            sps = log.sps()
            if _passes(before, step, schedule.log_every):
                log.rollout(epsilon=epsilon, sps=sps, n_updates=self.update.n_updates)
            log.show(epsilon=epsilon, sps=sps)
            if callback is not None and callback(log.progress(epsilon=epsilon, sps=sps)) is False:
                break
        log.stop()
        log.hparams(self.config.model_dump(mode="json"))  # beside what they gave so far
        return self

    def _train_round(self, step: int | None = None) -> None:
        """`gradient_steps` updates, then the target sync if `step` (the env step the round
        is due at; None: now) has entered a new `target_update_interval` block."""
        step = self.num_timesteps if step is None else step
        schedule = self.config.schedule
        batch_size = self.config.optimisation.batch_size
        if not self.config.replay.prioritized:
            for _ in range(schedule.gradient_steps):
                self.log.updated(*self.update.step(self.replay.sample(batch_size)))
        else:
            beta = self.priority_beta(step)
            for _ in range(schedule.gradient_steps):
                batch = self.replay.sample(batch_size, beta=beta)
                self.log.updated(*self.update.step(batch))
                assert self.update.errors is not None  # a weighted batch's
                self.replay.update_priorities(batch.indices, self.update.errors)
        block = step // schedule.target_update_interval
        if block != self.target_block:
            self.update.update_target()
            self.target_block = block

    def priority_beta(self, step: int | None = None) -> float:
        """Prioritized replay's importance-sampling exponent at env `step` (None: now):
        `priority_beta0` at step 0, rising linearly to 1 at `priority_horizon` (the end of the
        first `learn`)."""
        step = self.num_timesteps if step is None else step
        beta0 = self.config.replay.priority_beta0
        horizon = self.priority_horizon or 1
        return beta0 + (1.0 - beta0) * min(1.0, step / horizon)

    # -- curriculum stages ---------------------------------------------------------------------

    def set_stage(self, env: EnvSpec | None = None, *, epsilon: float | None = None) -> None:
        """Switch the training env to a curriculum stage's; weights, replay and counters stay.

        ``env`` None: the run's base env; its ``reward_spec`` None: the base's. ``epsilon`` is
        a floor on the schedule's epsilon for this stage (None: none). The running episode is
        abandoned (the replay closes it as truncated); with ``schedule.n_envs`` > 1 the N envs
        are built again from the stage's spec and each abandons its own.
        """
        if epsilon is not None and not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon: must be in [0, 1], got {epsilon}")
        spec = env if env is not None else self.base_env
        if spec.env_id != self.env_id:
            raise ValueError(f"env_id: a stage of {self.env_id} trains on it, not {spec.env_id}")
        if spec.reward_spec is None:
            spec = replace(spec, reward_spec=self.base_env.reward_spec)
        # Each builds (validates) the new envs before anything is replaced.
        if isinstance(self.collector, VectorCollector):
            self.collector.switch(self._train_envs(spec))
        else:
            self.collector.switch(spec.make(seed=self.seed))
        self.env_spec = spec
        self.epsilon_floor = epsilon
        self.evaluator.close()

    def _train_envs(
        self, spec: EnvSpec, first: gym.Env[Any, Any] | None = None
    ) -> list[gym.Env[Any, Any]]:
        """The ``schedule.n_envs`` training envs of ``spec``: env k made with the action-space
        seed ``seed + k``; ``first``: env 0, already built (the env object given to train on)."""
        n_envs = self.config.schedule.n_envs
        if isinstance(spec, GymEnvSpec) and spec.gym_spec is None:
            raise ValueError(
                f"schedule.n_envs: {n_envs} training envs are built from the env, but "
                f"{spec.env_id} is a Gymnasium env object without a spec (env.spec is None): "
                "pass DQN an env id, an EnvSpec or an env made with gymnasium.make, or set "
                "schedule.n_envs=1"
            )
        envs = [first if first is not None else spec.make(seed=self.seed)]
        envs += [spec.make(seed=self.seed + k) for k in range(1, n_envs)]
        return envs

    # -- evaluation, prediction, checkpoints ---------------------------------------------------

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
        base = eval_seed(self.seed, seed)
        return self.evaluator.run(self.env_spec, n_episodes, epsilon=epsilon, seed=base)

    def predict(
        self,
        observation: npt.ArrayLike,
        state: None = None,
        episode_start: npt.ArrayLike | None = None,
        deterministic: bool = True,
        *,
        strategy: Strategy | None = None,
    ) -> tuple[int | npt.NDArray[np.int64], None]:
        """SB3's ``(action, state)``: an int for one observation, an array for a batch (B, ...).

        ``state`` is always None (no recurrent state); ``episode_start`` is accepted and unused.
        Not ``deterministic``: epsilon is the config's final epsilon. ``strategy``: the
        executor acts under it (its skill, biases and action mask), as under a planner.
        """
        explore = 0.0 if deterministic else self.config.exploration.exploration_final_eps
        obs = np.asarray(observation)
        if obs.ndim == len(self.q_net.obs_shape) + 1:
            return self.executor.act_batch(obs, strategy, explore=explore)[0], None
        return self.executor.act(obs, strategy, explore=explore).action, None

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
        run_dir: PathLike | None = None,
        seed: int | None = None,
        device: str | torch.device = "auto",
    ) -> DQN:
        """Rebuild a DQN from a checkpoint, its env from the metadata (env id, overrides,
        reward spec), on ``device`` (checkpoints are device-free: one saved on a GPU loads on
        the CPU and back). With `resume`, also restore the optimizer, counters, RNG states and
        replay (when saved), so `learn` continues the run."""
        run_dir = Path(run_dir) if run_dir is not None else None
        return load_dqn(cls, path, resume=resume, run_dir=run_dir, seed=seed, device=device)

    def close(self) -> None:
        """Close the envs and the metrics files."""
        self.collector.env.close()
        self.evaluator.close()
        self.log.close()


def _multiples(after: int, upto: int, every: int) -> range:
    """The multiples of ``every`` in ``(after, upto]``: the env steps at which something due
    every ``every`` steps fired while the counter went from ``after`` to ``upto``."""
    return range((after // every + 1) * every, upto + 1, every)


def _passes(before: int, after: int, every: int) -> bool:
    """Whether going from env step ``before`` to ``after`` passed a multiple of ``every``
    (with one step: ``after % every == 0``)."""
    return after // every != before // every
