"""``DropActions``: an Atari game without some of its actions (e.g. Video Pinball's nudges).

Video Pinball's FIRE-plus-direction actions nudge the table, and held they tilt it: a tilted
table scores nothing until the ball drains (see ``VideoPinballDescriber``). A learner that
cannot take them cannot collapse onto them; the ``nudge=0`` override of ``make_env`` drops them.
The remaining actions keep their names and their order.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
from gymnasium.utils import RecordConstructorArgs

PINBALL_NUDGE_ACTIONS = ("UPFIRE", "RIGHTFIRE", "LEFTFIRE")


class DropActions(gym.ActionWrapper[Any, int, int], RecordConstructorArgs):
    """A ``Discrete`` action space of the game's actions minus ``drop`` (by ALE name)."""

    def __init__(self, env: gym.Env[Any, Any], drop: Sequence[str]) -> None:
        RecordConstructorArgs.__init__(self, drop=tuple(drop))
        gym.ActionWrapper.__init__(self, env)
        meanings: list[str] = env.unwrapped.get_action_meanings()  # type: ignore[attr-defined]
        unknown = sorted(set(drop) - set(meanings))
        if unknown:
            raise ValueError(f"drop: unknown action(s) {unknown}; this game has {meanings}")
        self.kept = [i for i, name in enumerate(meanings) if name not in set(drop)]
        if not self.kept:
            raise ValueError("drop: would leave no action")
        self.kept_action_names = [meanings[i] for i in self.kept]
        self.action_space = gym.spaces.Discrete(len(self.kept))  # type: ignore[assignment]

    def action(self, action: int) -> int:
        return self.kept[int(action)]
