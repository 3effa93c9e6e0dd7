"""The SB3-shaped surface: `DQN(config, env)` in its forms, `learn(total_timesteps)`,
`predict -> (action, state)`, `evaluate_policy -> (mean, std)`, and `run_dir/best/`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from hybrid_agent import DQN, EnvSpec, evaluate_policy
from hybrid_agent.contracts.checkpoint import BEST_DIR, META_FILE, STATE_META_FILE
from hybrid_agent.executor import GymEnvSpec, get_preset, load_config, read_meta

TINY = {
    "preset": "cartpole",
    "hidden_sizes": [16],
    "learning_starts": 50,
    "train_freq": 4,
    "gradient_steps": 1,
    "batch_size": 16,
    "buffer_size": 1000,
    "eval_every": 0,
}


class NoSpec(gym.Env[np.ndarray, int]):
    """A Gymnasium env built without gymnasium.make: no spec, no action names."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return np.full(3, self.t / 10, np.float32), float(action), self.t >= 10, False, {}


def test_positional_and_keyword_forms_are_one_call() -> None:
    config = load_config(TINY)
    a = DQN(config, EnvSpec("CartPole-v1"), seed=1)
    b = DQN(config=config, env=EnvSpec("CartPole-v1"), seed=1)
    a.learn(120)
    b.learn(total_timesteps=120)
    obs = np.random.default_rng(0).standard_normal((8, 4)).astype(np.float32)
    assert a.predict(obs)[0].tolist() == b.predict(obs)[0].tolist()


def test_a_preset_name_or_auto_and_an_env_id() -> None:
    named = DQN("cartpole", "CartPole-v1")
    auto = DQN("auto", "CartPole-v1")
    none = DQN(None, "CartPole-v1")
    assert named.config == auto.config == none.config == get_preset("cartpole")
    assert named.env_spec == EnvSpec("CartPole-v1")
    # The presets file's env overrides for the id: Video Pinball without the nudge actions.
    pinball = DQN("videopinball", "ALE/VideoPinball-v5")
    assert pinball.env_overrides == {"nudge": 0} and len(pinball.action_names) == 6
    pinball.close()


def test_a_gymnasium_env_object_trains_evaluates_and_saves(tmp_path: Path) -> None:
    env = gym.make("CartPole-v1")
    dqn = DQN(load_config(TINY), env, seed=0)
    assert dqn.env is env and isinstance(dqn.env_spec, GymEnvSpec)
    dqn.learn(150)
    assert len(dqn.evaluate(2)) == 2  # on gymnasium.make(env.spec)
    assert read_meta(dqn.save(tmp_path / "m")).env_id == "CartPole-v1"
    assert DQN.load(tmp_path / "m").env_id == "CartPole-v1"


def test_a_registered_hybrid_agent_id_reads_back_as_its_env_spec() -> None:
    pytest.importorskip("hybrid_agent.envs.registration")
    env = gym.make("hybrid_agent/CartPole-v1")
    assert DQN(load_config(TINY), env).env_spec == EnvSpec("CartPole-v1")


def test_an_env_without_a_spec_trains_and_evaluating_says_what_to_pass() -> None:
    dqn = DQN(load_config(TINY), NoSpec())
    assert dqn.action_names == ["ACTION_0", "ACTION_1"]
    dqn.learn(60)
    with pytest.raises(ValueError, match="pass DQN an env id or an EnvSpec"):
        dqn.evaluate(1)
    with pytest.raises(ValueError, match="Discrete action space and a Box"):
        DQN(load_config(TINY), _ContinuousActions())


class _ContinuousActions(NoSpec):
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)  # type: ignore[assignment]


def test_predict_is_sbs_action_and_state() -> None:
    dqn = DQN(load_config(TINY), "CartPole-v1")
    obs = np.zeros(4, np.float32)
    action, state = dqn.predict(obs)
    assert isinstance(action, int) and state is None
    actions, state = dqn.predict(np.stack([obs, obs, obs]), episode_start=np.ones(3, bool))
    assert isinstance(actions, np.ndarray) and actions.shape == (3,) and state is None
    assert dqn.predict(obs, deterministic=False, strategy=None)[1] is None


def test_evaluate_policy_takes_an_id_a_spec_or_an_env() -> None:
    dqn = DQN(load_config(TINY), "CartPole-v1", seed=2)
    by_id = evaluate_policy(dqn, "CartPole-v1", n_eval_episodes=3, seed=5)
    by_spec = evaluate_policy(dqn, EnvSpec("CartPole-v1"), n_eval_episodes=3, seed=5)
    by_env = evaluate_policy(dqn, gym.make("CartPole-v1"), n_eval_episodes=3, seed=5)
    assert by_id == by_spec == by_env  # the same seeded episodes, greedy
    mean, std = by_id
    assert mean >= 1.0 and std >= 0.0
    returns = dqn.evaluate(3, epsilon=0.0, seed=5)
    assert mean == pytest.approx(np.mean(returns)) and std == pytest.approx(np.std(returns))


def test_the_best_evaluation_is_saved_as_run_dir_best(tmp_path: Path) -> None:
    config = load_config({**TINY, "eval_every": 100, "eval_episodes": 2, "log_every": 100})
    dqn = DQN(config, "CartPole-v1", seed=0, run_dir=tmp_path)
    dqn.learn(600)
    dqn.close()
    evals = [
        (record["step"], record["eval/mean_reward"])
        for record in map(json.loads, (tmp_path / "metrics.jsonl").read_text().splitlines())
        if "eval/mean_reward" in record
    ]
    assert [step for step, _ in evals] == [100, 200, 300, 400, 500, 600]
    best = tmp_path / BEST_DIR
    assert (best / META_FILE).is_file() and not (best / STATE_META_FILE).exists()
    meta = read_meta(best)
    first_best = next(e for e in evals if e[1] == max(m for _, m in evals))
    assert meta.metrics["best_eval_mean"] == max(m for _, m in evals)
    assert (meta.steps_trained, meta.metrics["best_eval_step"]) == (first_best[0],) * 2
    loaded = DQN.load(best)
    assert loaded.num_timesteps == first_best[0]
    assert evaluate_policy(loaded, "CartPole-v1", n_eval_episodes=2)[0] >= 1.0


def test_the_best_so_far_survives_a_resume(tmp_path: Path) -> None:
    config = load_config({**TINY, "eval_every": 100, "eval_episodes": 1, "checkpoint_every": 200})
    dqn = DQN(config, "CartPole-v1", run_dir=tmp_path)
    dqn.learn(200)
    assert dqn.best_eval is not None
    path = dqn.save(tmp_path / "resume", include_state=True)
    assert DQN.load(path, resume=True).best_eval == dqn.best_eval


def test_run_dir_may_be_a_string_as_paths_are_elsewhere(tmp_path: Path) -> None:
    from hybrid_agent.executor import latest_checkpoint

    config = load_config({**TINY, "checkpoint_every": 100})
    dqn = DQN(config, "CartPole-v1", run_dir=str(tmp_path))
    dqn.learn(200)
    assert dqn.run_dir == tmp_path
    found = latest_checkpoint(str(tmp_path))
    assert found is not None and found.parent.parent == tmp_path
    resumed = DQN.load(found, resume=True, run_dir=str(tmp_path))
    assert resumed.run_dir == tmp_path and resumed.num_timesteps == 200
