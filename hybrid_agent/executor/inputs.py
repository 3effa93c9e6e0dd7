"""What `DQN(config, env)` accepts, resolved to a `DQNConfig` and an `EnvSpec`.

``config``: a `DQNConfig`, a preset name (``"cartpole"``, ``"videopinball"``), or ``"auto"`` /
None for the preset the presets file's ``[env]`` table gives the env id (`preset_for_env`).
``env``: an env id (built with `make_env`, with the preset's env overrides where the presets
file has them for that id), an `EnvSpec`, or a Gymnasium env object with a ``Discrete`` action
space and a ``Box`` observation (trained on as it is; evaluation envs come from
``gymnasium.make(env.spec)``, a `GymEnvSpec`). An env made from a ``hybrid_agent/<Game>-v5``
id is read back as the `EnvSpec` it was registered with, so its checkpoint names the plain id.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import RewardSpec
from hybrid_agent.envs import EnvSpec, action_names, allowed_overrides, env_family
from hybrid_agent.executor.config import (
    PRESET_ENV_OVERRIDES,
    PRESET_ENVS,
    SHIPPED_PRESETS,
    DQNConfig,
    get_preset,
    preset_for_env,
)

ConfigLike = DQNConfig | str | None
EnvLike = str | EnvSpec | gym.Env[Any, Any]
AUTO = "auto"
_REGISTERED_ENTRY_POINT = "hybrid_agent.envs.factory:make_env"  # registration.ENTRY_POINT


@dataclass(frozen=True)
class GymEnvSpec(EnvSpec):
    """The env of a Gymnasium env object: ``gymnasium.make(gym_spec)`` builds more of it (for
    evaluation). ``gym_spec`` None (an env built without ``gymnasium.make``): it can be trained
    on, but no other instance can be made, so evaluating raises."""

    gym_spec: Any = field(default=None, repr=False)  # gymnasium.envs.registration.EnvSpec

    def make(self, *, seed: int | None = None, render_mode: str | None = None) -> gym.Env[Any, Any]:
        if self.gym_spec is None:
            raise ValueError(
                f"env: {self.env_id} is a Gymnasium env object without a spec (env.spec is "
                "None), so no evaluation env can be built from it: pass DQN an env id or an "
                "EnvSpec, or build the env with gymnasium.make"
            )
        kwargs: dict[str, Any] = {} if render_mode is None else {"render_mode": render_mode}
        env: gym.Env[Any, Any] = gym.make(self.gym_spec, **kwargs)
        if seed is not None:
            env.action_space.seed(seed)
        return env


def resolve(
    config: ConfigLike, env: EnvLike, *, seed: int
) -> tuple[DQNConfig, EnvSpec, gym.Env[Any, Any] | None]:
    """``(config, env spec, the env object to train on or None)`` of ``DQN(config, env)``; an
    env object's action space is seeded with ``seed``, as `make_env` seeds the ones it makes."""
    given: gym.Env[Any, Any] | None = None
    if isinstance(env, gym.Env):
        given, spec = env, spec_of_env(env)
        given.action_space.seed(seed)
    elif isinstance(env, EnvSpec):
        spec = env
    elif isinstance(env, str):
        spec = EnvSpec(env)
    else:
        raise TypeError(f"env: an env id, an EnvSpec or a Gymnasium env, not {type(env)!r}")
    name: str | None = None
    if isinstance(config, DQNConfig):
        resolved = config
    elif config is None or config == AUTO:
        name = preset_for_env(spec.env_id)
    elif isinstance(config, str):
        name = config
    else:
        raise TypeError(f"config: a DQNConfig or a preset name, not {type(config)!r}")
    if name is not None:
        resolved = get_preset(name)
    if isinstance(env, str):
        spec = id_spec(env, name)
    if given is not None and not _unshaped(resolved.reward_spec):
        raise ValueError(
            "config: its reward_spec shapes the reward, which needs the env built here: "
            "pass DQN the env id or an EnvSpec instead of an env object"
        )
    return resolved, spec, given


def id_spec(env_id: str, preset: str | None = None) -> EnvSpec:
    """The env of an id alone: with the env overrides of ``preset`` when it was tuned on
    ``env_id``, else of the preset the presets file's ``[env]`` table gives the id, if any
    (``ALE/VideoPinball-v5``: ``nudge=0``, as the shipped model and the registered id)."""
    own = preset if preset is not None and PRESET_ENVS.get(preset) == env_id else None
    own = own or SHIPPED_PRESETS.env.get(env_id, "")
    return EnvSpec(env_id, PRESET_ENV_OVERRIDES.get(own, {}))


def spec_of_env(env: gym.Env[Any, Any]) -> EnvSpec:
    """The `EnvSpec` that builds more of ``env``: the registered `make_env` call for a
    ``hybrid_agent/`` id, else a `GymEnvSpec` of ``env.spec``."""
    if not isinstance(env.action_space, gym.spaces.Discrete) or not isinstance(
        env.observation_space, gym.spaces.Box
    ):
        raise ValueError(
            "env: DQN needs a Discrete action space and a Box observation space, got "
            f"{env.action_space} and {env.observation_space}"
        )
    gym_spec = env.spec
    if gym_spec is None:
        return GymEnvSpec(f"<{type(env.unwrapped).__name__}>")
    if gym_spec.entry_point == _REGISTERED_ENTRY_POINT:
        kwargs = dict(gym_spec.kwargs)
        env_id = str(kwargs.pop("env_id"))
        allowed = allowed_overrides(env_id)
        return EnvSpec(env_id, {k: v for k, v in kwargs.items() if k in allowed})
    return GymEnvSpec(gym_spec.id, gym_spec=gym_spec)


def spec_for_id(env_id: str, overrides: dict[str, Any], reward_spec: RewardSpec | None) -> EnvSpec:
    """A checkpoint's env: `make_env`'s for the ids it supports, else the Gymnasium id's."""
    try:
        env_family(env_id)
    except ValueError:
        if env_id not in gym.registry:
            raise
        return GymEnvSpec(env_id, gym_spec=gym.spec(env_id))
    return EnvSpec(env_id, overrides, reward_spec)


def spaces_of(env: gym.Env[Any, Any], env_id: str) -> tuple[tuple[int, ...], int, str, list[str]]:
    """``(observation shape, number of actions, observation dtype, action names)`` of the
    training env; an env whose actions have no names known gets ``ACTION_0``, ``ACTION_1``..."""
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ValueError(f"env_id: {env_id} has no discrete action space; DQN needs one")
    n_actions = int(env.action_space.n)
    try:
        names = action_names(env)
    except ValueError:
        names = [f"ACTION_{i}" for i in range(n_actions)]
    space = env.observation_space
    return tuple(space.shape or ()), n_actions, np.dtype(space.dtype).name, names


def _unshaped(spec: RewardSpec | None) -> bool:
    return spec is None or not spec.terms
