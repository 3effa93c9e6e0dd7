"""`Strategist`: the seam through which a training run acts under a planner's `Strategy`.

`DQN.learn(..., strategist=...)` calls it around every env step; without one, training takes
the lean path (`Executor.select`). The executor side knows only this Protocol and `Strategy`:
who answers (a planner backend, a cadence, a worker thread) lives with the implementation
(`hybrid_agent.training.strategist.PlanningStrategist`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import Strategy


class Strategist(Protocol):
    """Gives the strategy in force at each training step and hears what happened.

    Calls come in this order: `episode_start` after every env reset `learn` makes, then for
    each step `before_step` and `after_step`. A strategist handed to `learn` in the middle of
    an episode (an earlier `learn` ran without it) sees `before_step` first. It outlives one
    `learn` call (a job learns in chunks), so its owner, not `learn`, releases it.
    """

    @property
    def planner_name(self) -> str:
        """The planner whose strategies this gives (`Planner.name`: `rules`, `llm`); a DQN
        trained under them with the guide margin records it as its checkpoint's `guided_by`."""

    def episode_start(
        self, env: gym.Env[Any, Any], obs: np.ndarray, info: Mapping[str, Any]
    ) -> None:
        """A new training episode began with `obs` (`info`: what `env.reset` returned)."""

    def before_step(self, env: gym.Env[Any, Any], obs: np.ndarray, step: int) -> Strategy | None:
        """The strategy for the action at `step` of the episode (0-based); None = none."""

    def step_features(self) -> Mapping[str, float] | None:
        """The describer features of the step `before_step` last answered, for the rules of
        its strategy (None = not measured: no rule holds)."""

    def after_step(self, reward: float, info: Mapping[str, Any], action: int) -> None:
        """`action` was taken; `reward` is the training (shaped) reward, `info` the env's."""
