"""Exploration schedules: linear epsilon decay and a Boltzmann temperature decay."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hybrid_agent.executor.config import ExplorationConfig


@dataclass(frozen=True, slots=True)
class LinearSchedule:
    """`start` at step 0, linearly to `end` at step `steps`, then `end`."""

    start: float
    end: float
    steps: int

    def __call__(self, step: int) -> float:
        if step >= self.steps:
            return self.end
        return self.start + (self.end - self.start) * (step / self.steps)


@dataclass(frozen=True, slots=True)
class Exploration:
    """What the acting side needs each step: an epsilon, or a Boltzmann temperature."""

    kind: Literal["epsilon", "boltzmann"]
    schedule: LinearSchedule
    floor: float | None = None  # a curriculum stage's epsilon floor (epsilon-greedy only)

    @classmethod
    def of(cls, config: ExplorationConfig, steps: int, floor: float | None = None) -> Exploration:
        """The config's schedule (epsilon or Boltzmann tau) decaying over `steps` env steps."""
        if config.kind == "epsilon":
            start, end = config.exploration_initial_eps, config.exploration_final_eps
        else:
            start, end = config.boltzmann_initial_tau, config.boltzmann_final_tau
        return cls(config.kind, LinearSchedule(start, end, max(steps, 1)), floor)

    def epsilon(self, step: int) -> float:
        """Epsilon at `step` (0 under Boltzmann unless a floor applies)."""
        value = self.schedule(step) if self.kind == "epsilon" else 0.0
        return value if self.floor is None else max(value, self.floor)

    def temperature(self, step: int) -> float | None:
        """Boltzmann temperature at `step`; None under epsilon-greedy."""
        return self.schedule(step) if self.kind == "boltzmann" else None
