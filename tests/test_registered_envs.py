"""``hybrid_agent/<id>``: Gymnasium ids that build exactly what ``make_env`` builds."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import hybrid_agent.envs.registration as registration
from hybrid_agent.envs import SPACE_OVERRIDES, action_names, make_env
from hybrid_agent.executor.config import PRESET_ENV_OVERRIDES, PRESET_ENVS, preset_for_env

ROOT = Path(__file__).resolve().parents[1]
VP = "ALE/VideoPinball-v5"
SHIPPED_META = ROOT / "hybrid_agent" / "assets" / "models" / "videopinball-dqn" / "meta.json"


def _same_rollout(a: gym.Env[Any, Any], b: gym.Env[Any, Any], actions: list[int]) -> None:
    """Same seed and actions -> the same observations, rewards and ends, step by step."""
    assert a.observation_space == b.observation_space
    assert a.action_space == b.action_space
    obs_a, _ = a.reset(seed=7)
    obs_b, _ = b.reset(seed=7)
    np.testing.assert_array_equal(obs_a, obs_b)
    for i, action in enumerate(actions):
        obs_a, r_a, term_a, trunc_a, _ = a.step(action)
        obs_b, r_b, term_b, trunc_b, _ = b.step(action)
        np.testing.assert_array_equal(obs_a, obs_b, err_msg=f"step {i}")
        assert (r_a, term_a, trunc_a) == (r_b, term_b, trunc_b), f"step {i}"
        if term_a or trunc_a:
            break


def test_the_pinball_id_is_make_env_with_the_presets_overrides() -> None:
    overrides: dict[str, Any] = dict(PRESET_ENV_OVERRIDES[preset_for_env(VP)])
    registered = gym.make("hybrid_agent/VideoPinball-v5")
    direct = make_env(VP, **overrides)
    try:
        assert registered.action_space == gym.spaces.Discrete(6)
        assert action_names(registered) == ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN"]
        # DOWN then FIRE launches the ball, so the rollout reaches the flippers and scores.
        _same_rollout(registered, direct, [5] * 8 + [1] + [0, 3, 4, 2] * 20)
    finally:
        registered.close()
        direct.close()


def test_the_pinball_id_bakes_in_what_the_preset_and_shipped_model_use() -> None:
    """nudge=0: the space override of the preset VP trains with, and the shipped model's."""
    baked = registration.REGISTERED_OVERRIDES[VP]
    assert set(baked) <= SPACE_OVERRIDES
    name = preset_for_env(VP)
    assert name == "videopinball" and PRESET_ENVS[name] == VP
    preset = {k: v for k, v in PRESET_ENV_OVERRIDES[name].items() if k in SPACE_OVERRIDES}
    assert baked == preset == {"nudge": 0}
    meta = json.loads(SHIPPED_META.read_text())
    assert meta["env_id"] == VP
    assert {k: v for k, v in meta["env_overrides"].items() if k in SPACE_OVERRIDES} == baked


def test_make_keywords_reach_make_env() -> None:
    env = gym.make("hybrid_agent/VideoPinball-v5", nudge=1)  # all nine actions back
    try:
        assert env.action_space == gym.spaces.Discrete(9)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "MountainCar-v0", "Acrobot-v1"])
def test_classic_ids_are_make_env(env_id: str) -> None:
    registered = gym.make(f"hybrid_agent/{env_id}")
    direct = make_env(env_id)
    try:
        n = int(direct.action_space.n)  # type: ignore[attr-defined]
        _same_rollout(registered, direct, [i % n for i in range(60)])
    finally:
        registered.close()
        direct.close()


def test_breakout_and_the_other_ale_games_are_registered() -> None:
    ids = set(gym.registry)
    assert {"hybrid_agent/Breakout-v5", "hybrid_agent/VideoPinball-v5"} <= ids
    for env_id in ("CartPole-v1", "MountainCar-v0", "Acrobot-v1"):
        assert f"hybrid_agent/{env_id}" in ids
    ale_games = [s.id for s in gym.registry.values() if s.namespace == "ALE" and s.version == 5]
    assert all(registration.registered_id(g) in ids for g in ale_games)
    env = gym.make("hybrid_agent/Breakout-v5")
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    finally:
        env.close()


def test_registering_again_changes_nothing() -> None:
    before = dict(gym.registry)
    registration.register_envs()
    assert dict(gym.registry) == before


def test_module_colon_id_registers_in_a_fresh_interpreter() -> None:
    """Gymnasium 1.x loads no plugins: ``"module:id"`` imports the registering module."""
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('hybrid_agent.envs.registration:hybrid_agent/CartPole-v1')\n"
        "print(env.observation_space.shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip().splitlines()[-1] == "(4,)"


def test_sb3_dqn_trains_on_the_registered_pinball_env() -> None:
    """SB3 takes the (4, 84, 84) uint8 frames as they are: channel-first images, no transpose."""
    sb3 = pytest.importorskip("stable_baselines3", reason="stable_baselines3 (the bench extra)")
    from stable_baselines3.common.vec_env import VecTransposeImage

    env = gym.make("hybrid_agent/VideoPinball-v5")
    model = sb3.DQN(
        "CnnPolicy",
        env,
        buffer_size=1000,
        learning_starts=100,
        batch_size=32,
        train_freq=4,
        target_update_interval=100,
        seed=0,
        device="cpu",
    )
    assert not isinstance(model.get_env(), VecTransposeImage)
    assert model.observation_space == env.observation_space
    model.learn(300)
    assert model.num_timesteps == 300
    action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
    assert 0 <= int(action) < 6
    env.close()


def test_a_registered_classic_env_still_names_its_actions() -> None:
    import gymnasium

    import hybrid_agent.envs.registration  # noqa: F401  (registers the ids)
    from hybrid_agent.envs import action_names

    env = gymnasium.make("hybrid_agent/CartPole-v1")
    try:
        assert action_names(env) == ["LEFT", "RIGHT"]
    finally:
        env.close()
