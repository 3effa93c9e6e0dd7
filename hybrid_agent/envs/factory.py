"""``make_env``: every environment the project runs, built the same way, plus its ``TaskInfo``;
``EnvSpec``: what a caller hands over so that someone else can build its envs."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium as gym
from gymnasium.wrappers import AtariPreprocessing, FrameStackObservation, TimeLimit

from hybrid_agent.contracts import RewardSpec, TaskInfo
from hybrid_agent.envs.action_subset import PINBALL_NUDGE_ACTIONS, DropActions
from hybrid_agent.envs.describers import describer_for
from hybrid_agent.envs.families import (
    ATARI_NOTES,
    CLASSIC_CONTROL,
    action_names,
    env_family,
    register_ale,
)
from hybrid_agent.envs.fire_reset import FireOnReset
from hybrid_agent.envs.life_loss import LifeLossInfo
from hybrid_agent.envs.overrides import allowed_overrides, validate_overrides
from hybrid_agent.envs.shaping import RewardShapingWrapper

STICKY_ACTIONS = 0.25  # ALE v5's default repeat_action_probability
NOOP_MAX = 30
FRAME_SKIP = 4
SCREEN_SIZE = 84
FRAME_STACK = 4


def make_env(
    env_id: str,
    *,
    seed: int | None = None,
    render_mode: str | None = None,
    reward_spec: RewardSpec | None = None,
    full_action_space: bool = False,
    **overrides: Any,
) -> gym.Env[Any, Any]:
    """Build ``env_id`` with the project's preprocessing and ``info`` keys.

    ``ALE/<Game>-v5``: ALE at ``frameskip=1`` (sticky actions 0.25 unless overridden, v5's
    108,000-frame cap), ``AtariPreprocessing`` (frame skip 4, 84x84 grayscale, up to 30 random
    no-ops at reset), FIRE pressed after reset when the game has FIRE, lives info, and a
    4-frame stack: observations are uint8 arrays of shape (4, 84, 84).
    Classic control (CartPole-v1, MountainCar-v0, Acrobot-v1): float32 vectors, as Gymnasium
    makes them.

    Every env reports ``info["lives"]`` and ``info["life_lost"]`` (0 and always False for games
    without lives) and, from the outermost wrapper, ``info["raw_reward"]`` (the game's reward)
    and ``info["shaped_reward"]``. Without ``reward_spec`` the reward is passed through unchanged
    by the same wrapper with an empty spec.

    Args:
        env_id: ``ALE/<Game>-v5`` or a supported classic-control id.
        seed: Seeds the action space (for reproducible ``action_space.sample()``). The env's own
            RNG is seeded by the caller's first ``env.reset(seed=...)``, as in Gymnasium.
        render_mode: Passed to ``gymnasium.make``.
        reward_spec: Shaping recipe applied by :class:`RewardShapingWrapper`.
        full_action_space: Atari only: all 18 ALE actions instead of the game's minimal set.
        **overrides: Only the whitelisted ones (``ENV_OVERRIDES``); ``max_episode_steps``
            truncates after that many agent steps.

    Raises:
        ValueError: Unknown env id, or an override that is unknown, mistyped or out of range.
    """
    family = env_family(env_id)
    checked: dict[str, Any] = validate_overrides(env_id, overrides)
    max_steps = checked.pop("max_episode_steps", None)
    env: gym.Env[Any, Any]
    if family == "atari":
        env = _make_atari(env_id, render_mode, full_action_space, checked)
        if max_steps is not None:
            env = TimeLimit(env, max_episode_steps=int(max_steps))
    else:
        if full_action_space:
            raise ValueError(f"full_action_space is for Atari games only, not {env_id}")
        if max_steps is not None:
            # Replaces the registered TimeLimit instead of nesting a second one inside it.
            checked["max_episode_steps"] = max_steps
        env = LifeLossInfo(gym.make(env_id, render_mode=render_mode, **checked))
    env = RewardShapingWrapper(env, reward_spec or RewardSpec(), describer_for(env_id))
    if seed is not None:
        env.action_space.seed(seed)
    return env


@dataclass(frozen=True)
class EnvSpec:
    """An env to build, as often as needed: ``make_env(env_id, reward_spec=..., **overrides)``.

    The DQN trains on one (``DQN(env=EnvSpec(...))``) and builds its evaluation envs from it;
    a curriculum stage is another. ``overrides`` are copied (read-only) and checked when an env
    is made; ``reward_spec`` None: unshaped (the DQN reads None as its config's default).
    """

    env_id: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    reward_spec: RewardSpec | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "overrides", MappingProxyType(dict(self.overrides)))

    def make(self, *, seed: int | None = None, render_mode: str | None = None) -> gym.Env[Any, Any]:
        """A new env of this spec (``seed``, ``render_mode``: as in :func:`make_env`)."""
        return make_env(
            self.env_id,
            seed=seed,
            render_mode=render_mode,
            reward_spec=self.reward_spec,
            **self.overrides,
        )


def _make_atari(
    env_id: str, render_mode: str | None, full_action_space: bool, overrides: dict[str, Any]
) -> gym.Env[Any, Any]:
    register_ale()
    noop_max = int(overrides.pop("noop_max", NOOP_MAX))
    nudge = bool(overrides.pop("nudge", 1))
    overrides.setdefault("repeat_action_probability", STICKY_ACTIONS)
    env: gym.Env[Any, Any] = gym.make(
        env_id,
        frameskip=1,  # AtariPreprocessing skips frames (and max-pools the last two)
        full_action_space=full_action_space,
        render_mode=render_mode,
        **overrides,
    )
    env = AtariPreprocessing(
        env,
        noop_max=noop_max,
        frame_skip=FRAME_SKIP,
        screen_size=SCREEN_SIZE,
        grayscale_obs=True,
    )
    if "FIRE" in action_names(env):
        env = FireOnReset(env)
    env = LifeLossInfo(env)
    env = FrameStackObservation(env, stack_size=FRAME_STACK)
    if not nudge:  # outermost of the game's wrappers: FireOnReset indexes the full action set
        env = DropActions(env, PINBALL_NUDGE_ACTIONS)
    return env


def task_info(env_id: str, *, full_action_space: bool = False, **overrides: Any) -> TaskInfo:
    """What a planner needs to know about ``env_id`` to shape rewards or plan a curriculum."""
    checked = validate_overrides(env_id, overrides)
    names, has_lives = _probe(env_id, full_action_space, tuple(sorted(checked.items())))
    family = env_family(env_id)
    if family == "classic_control":
        description = CLASSIC_CONTROL[env_id].description
    else:
        sticky = checked.get("repeat_action_probability", STICKY_ACTIONS)
        description = (
            f"{env_id}: Atari 2600 game (ALE). One agent step = {FRAME_SKIP} frames; the agent "
            f"sees {FRAME_STACK} stacked {SCREEN_SIZE}x{SCREEN_SIZE} grayscale frames; sticky "
            f"actions p={sticky:g}; episodes end at game over or 108,000 frames. "
            + ATARI_NOTES.get(env_id, "")
        ).strip()
    return TaskInfo(
        env_id=env_id,
        family=family,
        action_names=list(names),
        features=describer_for(env_id).feature_names,
        has_lives=has_lives,
        env_overrides=sorted(allowed_overrides(env_id)),
        description=description,
    )


@functools.cache
def _probe(
    env_id: str, full_action_space: bool, overrides: tuple[tuple[str, Any], ...]
) -> tuple[tuple[str, ...], bool]:
    """Action names and whether the game has lives, from one reset of a real env (cached)."""
    env = make_env(env_id, full_action_space=full_action_space, **dict(overrides))
    try:
        _, info = env.reset(seed=0)
        return tuple(action_names(env)), info["lives"] > 0
    finally:
        env.close()
