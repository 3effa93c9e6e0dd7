"""Report lives and the loss of a life in ``info`` on every step."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium.utils import RecordConstructorArgs


class LifeLossInfo(gym.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """Set ``info["lives"]`` (int) and ``info["life_lost"]`` (bool) on reset and every step.

    Lives are read from the inner env's ``info["lives"]`` (ALE reports it). Envs without lives
    (classic control, and Atari games without a lives counter, for which ALE reports 0) get
    ``lives == 0`` and ``life_lost`` is always False. A life lost on the final step of an
    episode counts: ``life_lost`` is True there too.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        RecordConstructorArgs.__init__(self)  # env.spec can then rebuild the wrapper stack
        gym.Wrapper.__init__(self, env)
        self._lives = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._lives = int(info.get("lives", 0))
        info["lives"] = self._lives
        info["life_lost"] = False
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = int(info.get("lives", 0))
        info["lives"] = lives
        info["life_lost"] = lives < self._lives
        self._lives = lives
        return obs, reward, terminated, truncated, info
