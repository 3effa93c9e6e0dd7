"""`DQN`: the SB3-like training surface (learn / evaluate / predict / save / load).

The loop is CleanRL's: act (epsilon-greedy or Boltzmann through the `Executor`), step, store in
the replay, and every `train_freq` steps after `learning_starts` run `gradient_steps` updates
(`DQNUpdate.step`), then the target update when `target_update_interval` steps have passed.
Evaluation runs on separate env instances with its own RNG, so how often one evaluates never
changes the training trajectory: a run is a function of (config, env, seed) alone.
A `Strategist` passed to `learn` puts a planner's strategy on the training actions.
"""

from __future__ import annotations

import time
import warnings
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch

from hybrid_agent.contracts import RewardSpec, Strategy
from hybrid_agent.contracts.checkpoint import (
    CHECKPOINTS_DIR,
    MODEL_FILE,
    REPLAY_FILE,
    STATE_FILE,
    STATE_META_FILE,
    STEP_DIR_GLOB,
    step_dir_name,
)
from hybrid_agent.envs import action_names, make_env
from hybrid_agent.executor.checkpoint import (
    CheckpointError,
    PathLike,
    TrainState,
    load_tensors,
    load_weights,
    make_meta,
    read_meta,
    save_tensors,
    write_checkpoint,
    write_json,
)
from hybrid_agent.executor.config import DQNConfig
from hybrid_agent.executor.evaluation import EpisodeResults, eval_epsilon, play_episodes
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.exploration import Exploration, LinearSchedule
from hybrid_agent.executor.metrics import MetricsLogger, ProgressLine
from hybrid_agent.executor.networks import build_q_network
from hybrid_agent.executor.replay import Replay, load_replay, make_replay
from hybrid_agent.executor.strategist import Strategist
from hybrid_agent.executor.update import DQNUpdate, UpdateStats
from hybrid_agent.executor.value_transform import ScoreUnits, training_reward

_RECENT_EPISODES = 100  # window of the rollout/* means, as in SB3
_EVAL_SEED_OFFSET = 1_000_003  # eval envs never share a seed with the training env


@dataclass(frozen=True, slots=True)
class TrainProgress:
    """What `learn`'s callback sees after every env step."""

    step: int
    episodes: int
    sps: float
    recent_mean_raw_return: float | None
    epsilon: float
    loss: float | None
    q_mean: float | None
    last_eval_mean: float | None
    last_eval_returns: tuple[float, ...] | None


class DQN:
    """Deep Q-learning on one env, acting through an `Executor` (`.executor`)."""

    def __init__(
        self,
        *,
        config: DQNConfig,
        env_id: str,
        seed: int = 0,
        env_overrides: Mapping[str, Any] | None = None,
        reward_spec: RewardSpec | None = None,
        run_dir: Path | None = None,
    ) -> None:
        self.config = config
        self.env_id = env_id
        self.seed = int(seed)
        self.base_env_overrides = dict(env_overrides or {})
        self.base_reward_spec = reward_spec if reward_spec is not None else config.reward_spec
        self.env_overrides = dict(self.base_env_overrides)
        self.reward_spec = self.base_reward_spec
        if config.torch_threads is not None:
            torch.set_num_threads(config.torch_threads)
        torch.manual_seed(self.seed)
        acting_seed, replay_seed, env_seed = np.random.SeedSequence(self.seed).generate_state(3)
        self._env_seed = int(env_seed)
        self.env = self._make_env(self.env_overrides, self.reward_spec)
        space = self.env.observation_space
        obs_shape = tuple(space.shape or ())
        if not isinstance(self.env.action_space, gym.spaces.Discrete):
            raise ValueError(f"env_id: {env_id} has no discrete action space; DQN needs one")
        self.obs_dtype = np.dtype(space.dtype).name
        self.action_names = action_names(self.env)
        self.q_net = build_q_network(config, obs_shape, int(self.env.action_space.n))
        self.update = DQNUpdate(
            config=config,
            online=self.q_net,
            target=build_q_network(config, obs_shape, int(self.env.action_space.n)),
        )
        self.replay: Replay = make_replay(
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
            score_units=ScoreUnits.of(config, self.reward_spec),
        )
        self.num_timesteps = 0
        self.episodes = 0
        self.exploration_steps: int | None = None  # resolved by the first learn()
        self.epsilon_floor: float | None = None
        # The planner whose rules the guide margin taught this network (saved as the
        # checkpoint's `guided_by`); set by each `learn` with a strategist and the margin on.
        self.guided_by: str | None = None
        self.last_eval_returns: list[float] | None = None
        self._obs: np.ndarray | None = None
        self._episode = [0.0, 0.0, 0]  # raw return, shaped return, length of the running one
        self._recent: deque[tuple[float, float, int]] = deque(maxlen=_RECENT_EPISODES)
        self._recent_means: tuple[float, ...] = ()  # raw return, shaped return, length
        self._stats = UpdateStats()
        self._last_stats: dict[str, float | None] = {}
        self._target_block = 0
        self._eval_envs: list[gym.Env[Any, Any]] = []
        self.run_dir = run_dir
        self._logger = MetricsLogger(run_dir) if run_dir is not None else None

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
        `strategist` gives a `Strategy` for each step, applied by `Executor.act` with the
        schedule's epsilon as `explore` (a strategy's own epsilon overrides it; random actions
        come from its allowed actions only); the transitions go to the replay as always.
        Without one, acting takes the lean path. `learn` does not close the strategist.
        """
        if total_steps < 0:
            raise ValueError(f"total_steps: must be >= 0, got {total_steps}")
        if strategist is not None and self.config.optimisation.guide_margin > 0 and total_steps > 0:
            self.guided_by = strategist.planner_name
        if total_steps > 0:
            self._warn_about_idle_options(strategist)
        if self.exploration_steps is None:
            self.exploration_steps = self.config.exploration_horizon(total_steps)
        exploration = self._exploration()
        cfg = self.config.schedule
        start_step, start_time = self.num_timesteps, time.perf_counter()
        end = self.num_timesteps + total_steps
        bar = ProgressLine(end) if progress_bar else None
        if self._obs is None:
            self._obs, info = self.env.reset(seed=self._episode_seed())
            if strategist is not None:
                strategist.episode_start(self.env, self._obs, info)
        while self.num_timesteps < end:
            epsilon = exploration.epsilon(self.num_timesteps)
            self._collect(epsilon, exploration.temperature(self.num_timesteps), strategist)
            step = self.num_timesteps
            if step > cfg.learning_starts and step % cfg.train_freq == 0:
                self._train_round()
            if cfg.eval_every and step % cfg.eval_every == 0:
                self._evaluate_and_log()
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                self._checkpoint()
            sps = (step - start_step) / max(time.perf_counter() - start_time, 1e-9)
            if step % cfg.log_every == 0:
                self._log_rollout(epsilon, sps)
            if bar is not None:
                bar.show(step, sps, self._recent_mean(0), epsilon)
            if callback is not None and callback(self._progress(epsilon, sps)) is False:
                break
        if bar is not None:
            bar.close()
        return self

    def _collect(
        self, epsilon: float, temperature: float | None, strategist: Strategist | None
    ) -> None:
        obs = self._obs
        assert obs is not None
        episode = self._episode
        guide = -1
        if strategist is None:
            action, _ = self.executor.select(obs, epsilon=epsilon, temperature=temperature)
        else:
            strategy = strategist.before_step(self.env, obs, int(episode[2]))
            features = strategist.step_features()
            result = self.executor.act(
                obs, strategy, explore=epsilon, temperature=temperature, features=features
            )
            action, guide = result.action, result.guide
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        cfg = self.config.optimisation
        stored = training_reward(float(reward), clip=cfg.reward_clip, scale=cfg.reward_scale)
        # A lost life may end the bootstrap (the replay then opens a new episode at next_obs)
        # while the env plays on; the episode counters below follow the real episode.
        ends = terminated or (cfg.terminal_on_life_loss and bool(info.get("life_lost", False)))
        self.replay.add(obs, action, stored, next_obs, ends, truncated and not ends, guide=guide)
        self.num_timesteps += 1
        if strategist is not None:
            strategist.after_step(float(reward), info, action)
        episode[0] += info["raw_reward"]
        episode[1] += float(reward)
        episode[2] += 1
        if terminated or truncated:
            self._recent.append((episode[0], episode[1], int(episode[2])))
            self._recent_means = _column_means(self._recent)
            self.episodes += 1
            self._episode = [0.0, 0.0, 0]
            next_obs, start_info = self.env.reset()
            if strategist is not None:
                strategist.episode_start(self.env, next_obs, start_info)
        self._obs = next_obs

    def _warn_about_idle_options(self, strategist: Strategist | None) -> None:
        # Nothing in a run would show that an option learned nothing: say so once, up front.
        margin = self.config.optimisation.guide_margin
        if strategist is None and margin > 0:
            message = (
                f"guide_margin={margin} (no rule actions to learn from) will do nothing: "
                "learn() has no strategist: give it one, or a job a `strategy`"
            )
            warnings.warn(message, UserWarning, stacklevel=3)

    def _train_round(self) -> None:
        schedule = self.config.schedule
        batch_size = self.config.optimisation.batch_size
        for _ in range(schedule.gradient_steps):
            self._stats.add(*self.update.step(self.replay.sample(batch_size)))
        block = self.num_timesteps // schedule.target_update_interval
        if block != self._target_block:
            self.update.update_target()
            self._target_block = block

    def _exploration(self) -> Exploration:
        cfg = self.config.exploration
        assert self.exploration_steps is not None
        if cfg.kind == "epsilon":
            start, end = cfg.exploration_initial_eps, cfg.exploration_final_eps
        else:
            start, end = cfg.boltzmann_initial_tau, cfg.boltzmann_final_tau
        schedule = LinearSchedule(start, end, max(self.exploration_steps, 1))
        return Exploration(cfg.kind, schedule, self.epsilon_floor)

    # -- curriculum stages ---------------------------------------------------------------------

    def set_stage(
        self,
        *,
        env_overrides: Mapping[str, Any] | None = None,
        reward_spec: RewardSpec | None = None,
        epsilon: float | None = None,
    ) -> None:
        """Switch the training env to a curriculum stage; weights, replay and counters stay.

        None means the run's base value (the constructor's overrides and reward spec; no
        epsilon floor). `epsilon` is a floor on the schedule's epsilon for this stage. The
        running episode is abandoned (the replay closes it as truncated).
        """
        if epsilon is not None and not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon: must be in [0, 1], got {epsilon}")
        overrides = dict(env_overrides if env_overrides is not None else self.base_env_overrides)
        spec = reward_spec if reward_spec is not None else self.base_reward_spec
        new_env = self._make_env(overrides, spec)  # validates before anything is replaced
        self.env.close()
        self.env, self.env_overrides, self.reward_spec = new_env, overrides, spec
        self.executor.score_units = ScoreUnits.of(self.config, spec)
        self.epsilon_floor = epsilon
        self._close_eval_envs()
        self._obs = None
        self._episode = [0.0, 0.0, 0]

    def _make_env(
        self, overrides: dict[str, Any], reward_spec: RewardSpec | None
    ) -> gym.Env[Any, Any]:
        return make_env(self.env_id, seed=self.seed, reward_spec=reward_spec, **overrides)

    def _episode_seed(self) -> int:
        # A fresh reset (start, resume, new stage) is seeded by how far the run has come.
        return int(self._env_seed) + self.episodes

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
        if n_episodes < 1:
            raise ValueError(f"n_episodes: must be >= 1, got {n_episodes}")
        if epsilon is None:
            epsilon = eval_epsilon(self.config, self.env_id)
        base = self.seed + _EVAL_SEED_OFFSET if seed is None else int(seed)
        while len(self._eval_envs) < n_episodes:
            self._eval_envs.append(make_env(self.env_id, **self.env_overrides))
        evaluator = Executor(
            networks={"default": self.q_net}, action_names=self.action_names, seed=base
        )
        return play_episodes(
            evaluator,
            self._eval_envs[:n_episodes],
            seeds=[base + i for i in range(n_episodes)],
            epsilon=epsilon,
        )

    def predict(
        self, obs: npt.ArrayLike, strategy: Strategy | None = None, deterministic: bool = True
    ) -> int:
        """The executor's action for `obs` (epsilon = the config's final epsilon if not
        deterministic)."""
        explore = 0.0 if deterministic else self.config.exploration.exploration_final_eps
        return self.executor.act(obs, strategy, explore=explore).action

    def _evaluate_and_log(self) -> None:
        results = self._evaluate(self.config.schedule.eval_episodes, None, None)
        self.last_eval_returns = results.returns
        if self._logger is not None:
            self._logger.log(
                self.num_timesteps,
                {
                    "eval/mean_reward": results.mean_return,
                    "eval/std_reward": float(np.std(results.returns)),
                    "eval/mean_ep_length": float(np.mean(results.lengths)),
                },
            )

    def _close_eval_envs(self) -> None:
        for env in self._eval_envs:
            env.close()
        self._eval_envs = []

    # -- metrics and progress ------------------------------------------------------------------

    def _recent_mean(self, field: int) -> float | None:
        return self._recent_means[field] if self._recent_means else None

    def _log_rollout(self, epsilon: float, sps: float) -> None:
        self._last_stats = self._stats.means()
        self._stats = UpdateStats()
        if self._logger is None:
            return
        self._logger.log(
            self.num_timesteps,
            {
                "rollout/ep_rew_mean": self._recent_mean(0),
                "rollout/ep_shaped_rew_mean": self._recent_mean(1),
                "rollout/ep_len_mean": self._recent_mean(2),
                "rollout/exploration_rate": epsilon,
                **self._last_stats,
                "train/n_updates": self.update.n_updates,
                "time/fps": sps,
                "time/total_timesteps": self.num_timesteps,
                "time/episodes": self.episodes,
            },
        )

    def _progress(self, epsilon: float, sps: float) -> TrainProgress:
        evals = self.last_eval_returns
        return TrainProgress(
            step=self.num_timesteps,
            episodes=self.episodes,
            sps=sps,
            recent_mean_raw_return=self._recent_mean(0),
            epsilon=epsilon,
            loss=self._last_stats.get("train/loss"),
            q_mean=self._last_stats.get("train/q_mean"),
            last_eval_mean=float(np.mean(evals)) if evals else None,
            last_eval_returns=tuple(evals) if evals else None,
        )

    # -- checkpoints ---------------------------------------------------------------------------

    def save(self, path: PathLike, *, include_state: bool = False) -> Path:
        """Write a checkpoint directory: weights + metadata, and with `include_state` the
        target network, optimizer, counters, RNG states and (per config) the replay."""
        evals = self.last_eval_returns
        metrics = {
            "recent_mean_raw_return": self._recent_mean(0),
            "recent_mean_shaped_return": self._recent_mean(1),
            "last_eval_mean": float(np.mean(evals)) if evals else None,
        }
        meta = make_meta(
            env_id=self.env_id,
            config=self.config,
            network=self.q_net,
            obs_dtype=self.obs_dtype,
            action_names=self.action_names,
            steps_trained=self.num_timesteps,
            metrics={k: v for k, v in metrics.items() if v is not None},
            reward_spec=self.reward_spec or RewardSpec(),
            env_overrides=self.env_overrides,
            guided_by=self.guided_by,
        )
        return write_checkpoint(
            path, meta, self.q_net, self._write_state if include_state else lambda _: None
        )

    def _write_state(self, directory: Path) -> None:
        tensors = {f"target.{k}": v for k, v in self.update.target.state_dict().items()}
        optimizer = self.update.optimizer.state_dict()
        for index, values in optimizer["state"].items():
            tensors.update({f"optim.{index}.{name}": t for name, t in values.items()})
        tensors["rng.torch"] = torch.get_rng_state()
        save_tensors(directory / STATE_FILE, tensors)
        state = TrainState(
            seed=self.seed,
            num_timesteps=self.num_timesteps,
            episodes=self.episodes,
            n_updates=self.update.n_updates,
            exploration_steps=self.exploration_steps,
            epsilon_floor=self.epsilon_floor,
            target_block=self._target_block,
            base_env_overrides=self.base_env_overrides,
            base_reward_spec=self.base_reward_spec,
            recent_episodes=list(self._recent),
            last_eval_returns=self.last_eval_returns,
            optimizer_param_groups=optimizer["param_groups"],
            acting_rng=self.executor.rng_state,
        )
        write_json(directory / STATE_META_FILE, state.model_dump(mode="json"))
        if self.config.replay.checkpoint_replay:
            self.replay.save(directory / REPLAY_FILE)

    @classmethod
    def load(
        cls,
        path: PathLike,
        *,
        resume: bool = False,
        run_dir: Path | None = None,
        seed: int | None = None,
    ) -> DQN:
        """Rebuild a DQN from a checkpoint. With `resume`, also restore the optimizer,
        counters, RNG states and replay (when saved), so `learn` continues the run."""
        path = Path(path)
        meta = read_meta(path)
        state = TrainState.read(path / STATE_META_FILE) if resume else None
        dqn = cls(
            config=meta.config,
            env_id=meta.env_id,
            seed=seed if seed is not None else (state.seed if state else 0),
            env_overrides=state.base_env_overrides if state else meta.env_overrides,
            reward_spec=(state.base_reward_spec if state else meta.reward_spec) or RewardSpec(),
            run_dir=run_dir,
        )
        if dqn.action_names != meta.action_names or list(dqn.q_net.obs_shape) != list(
            meta.observation.shape
        ):
            raise CheckpointError(
                f"{path}: checkpoint spaces {meta.observation.shape} {meta.action_names} do not "
                f"match {meta.env_id}'s {list(dqn.q_net.obs_shape)} {dqn.action_names}"
            )
        load_weights(dqn.q_net, load_tensors(path / MODEL_FILE), path / MODEL_FILE)
        dqn.update.target.load_state_dict(dqn.q_net.state_dict())
        dqn.num_timesteps = meta.steps_trained
        dqn.guided_by = meta.guided_by
        if state is not None:
            dqn._restore(path, state, meta.env_overrides, meta.reward_spec)
        return dqn

    def _restore(
        self,
        path: Path,
        state: TrainState,
        env_overrides: dict[str, Any],
        reward_spec: RewardSpec | None,
    ) -> None:
        tensors = load_tensors(path / STATE_FILE)
        prefix = "target."
        target = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        load_weights(self.update.target, target, path / STATE_FILE)
        optimizer_state: dict[int, dict[str, torch.Tensor]] = {}
        for key, tensor in tensors.items():
            if key.startswith("optim."):
                _, index, name = key.split(".", 2)
                optimizer_state.setdefault(int(index), {})[name] = tensor
        try:
            self.update.optimizer.load_state_dict(
                {"state": optimizer_state, "param_groups": state.optimizer_param_groups}
            )
            torch.set_rng_state(tensors["rng.torch"])
        except (KeyError, ValueError, RuntimeError) as error:
            raise CheckpointError(f"{path / STATE_FILE}: optimizer or RNG state: {error}") from None
        self.executor.rng_state = state.acting_rng
        self.num_timesteps = state.num_timesteps
        self.episodes = state.episodes
        self.update.n_updates = state.n_updates
        self.exploration_steps = state.exploration_steps
        self._target_block = state.target_block
        self.last_eval_returns = state.last_eval_returns
        self._recent.extend((float(a), float(b), int(c)) for a, b, c in state.recent_episodes)
        if self._recent:
            self._recent_means = _column_means(self._recent)
        if (path / REPLAY_FILE).is_file():
            replay = load_replay(path / REPLAY_FILE)
            if replay.obs_shape != self.replay.obs_shape or replay.capacity != self.replay.capacity:
                raise CheckpointError(f"{path / REPLAY_FILE}: replay does not fit the config")
            self.replay = replay
        if env_overrides != self.env_overrides or reward_spec != self.reward_spec:
            self.set_stage(
                env_overrides=env_overrides, reward_spec=reward_spec, epsilon=state.epsilon_floor
            )
        self.epsilon_floor = state.epsilon_floor

    def _checkpoint(self) -> None:
        """Periodic checkpoint under `run_dir/checkpoints/`; only the newest keeps resume state."""
        if self.run_dir is None:
            return
        root = self.run_dir / CHECKPOINTS_DIR
        newest = self.save(root / step_dir_name(self.num_timesteps), include_state=True)
        for older in root.glob(STEP_DIR_GLOB):
            if older != newest:
                for name in (STATE_FILE, STATE_META_FILE, REPLAY_FILE):
                    (older / name).unlink(missing_ok=True)

    def close(self) -> None:
        """Close the envs and the metrics files."""
        self.env.close()
        self._close_eval_envs()
        if self._logger is not None:
            self._logger.close()


def _column_means(episodes: deque[tuple[float, float, int]]) -> tuple[float, ...]:
    return tuple(float(np.mean(column)) for column in zip(*episodes, strict=True))
