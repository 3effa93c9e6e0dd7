"""Press FIRE after every reset, for Atari games that wait for it before play starts."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.utils import RecordConstructorArgs


class FireOnReset(gym.Wrapper[Any, Any, Any, Any], RecordConstructorArgs):
    """After ``reset``, take the FIRE action once and return what follows it.

    Many Atari games show a static screen until FIRE is pressed; without this wrapper an
    untrained agent can spend an episode's exploration budget just starting the game. The reward
    of the FIRE step is dropped (it belongs to no agent decision). If FIRE ends the episode, the
    env is reset again without pressing it, so ``reset`` always returns a live state.
    """

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        RecordConstructorArgs.__init__(self)  # env.spec can then rebuild the wrapper stack
        gym.Wrapper.__init__(self, env)
        meanings: list[str] = env.unwrapped.get_action_meanings()  # type: ignore[attr-defined]
        if "FIRE" not in meanings:
            raise ValueError(f"FireOnReset needs a FIRE action; this env has {meanings}")
        self._fire = meanings.index("FIRE")

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self.env.reset(seed=seed, options=options)
        obs, _, terminated, truncated, info = self.env.step(self._fire)
        if terminated or truncated:
            obs, info = self.env.reset(options=options)
        return obs, info
