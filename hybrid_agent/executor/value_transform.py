"""Update-side transforms of rewards and values; the reported game score never sees them.

- Reward clipping and scaling (Nature DQN clips each step's reward to [-1, 1]) change what the
  replay stores, so they apply per step, before the n-step sums.
- Value rescaling (Pohlen et al. 2018, "Observe and Look Further"; used by R2D2 and Ape-X DQfD)
  lets the network fit returns that span orders of magnitude without clipping them away:
  the network learns ``h(Q)`` with ``h(x) = sign(x)(sqrt(|x| + 1) - 1) + eps*x`` and the
  n-step target becomes ``h(R + gamma^n * h_inv(Q_target(s', a')))``. ``h`` is strictly
  increasing, so the greedy action (and any bias that keeps the order) is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from hybrid_agent.contracts import RewardSpec
    from hybrid_agent.executor.config import DQNConfig

DEFAULT_RESCALE_EPS = 1e-3  # the paper's epsilon


def h(x: torch.Tensor, eps: float = DEFAULT_RESCALE_EPS) -> torch.Tensor:
    """The rescaling ``sign(x)(sqrt(|x| + 1) - 1) + eps*x``."""
    return torch.sign(x) * (torch.sqrt(x.abs() + 1.0) - 1.0) + eps * x


def h_inv(y: torch.Tensor, eps: float = DEFAULT_RESCALE_EPS) -> torch.Tensor:
    """The exact inverse of :func:`h` (closed form of the quadratic in ``sqrt(|x| + 1)``)."""
    root = (torch.sqrt(1.0 + 4.0 * eps * (y.abs() + 1.0 + eps)) - 1.0) / (2.0 * eps)
    return torch.sign(y) * (root * root - 1.0)


def training_reward(reward: float, *, clip: float | None, scale: float) -> float:
    """What the replay stores for one step's (shaped) reward: clipped, then scaled."""
    if clip is not None:
        reward = min(max(reward, -clip), clip)
    value = reward * scale
    if not math.isfinite(value):
        raise ValueError(f"reward: not a finite number after clip/scale ({reward!r} * {scale})")
    return value


@dataclass(frozen=True, slots=True)
class ScoreUnits:
    """How to read a network's Q-values as discounted game score (what a lookahead on a copy of
    the game adds to the score it saw, for what follows its horizon).

    Only a network whose training reward was the game score (scaled, perhaps rescaled by ``h``)
    has such units: :meth:`of` answers None where rewards were clipped or shaped.
    """

    gamma: float
    reward_scale: float = 1.0
    rescale_eps: float | None = None  # None: the network learned Q itself, not h(Q)

    @classmethod
    def of(cls, config: DQNConfig, reward_spec: RewardSpec | None = None) -> ScoreUnits | None:
        """The units of a network trained under ``config`` and ``reward_spec`` (the shaping it
        was trained with, where a run or a checkpoint's metadata names one; else the config's)."""
        spec = reward_spec if reward_spec is not None else config.reward_spec
        shaped = spec is not None and (bool(spec.terms) or spec.clip is not None)
        opt = config.optimisation
        if opt.reward_clip is not None or shaped:
            return None
        return cls(
            gamma=opt.gamma,
            reward_scale=opt.reward_scale,
            rescale_eps=opt.value_rescale_eps if opt.value_rescale else None,
        )

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """``q`` (any shape, the network's value space) in game score."""
        values = torch.from_numpy(np.asarray(q, dtype=np.float64))
        if self.rescale_eps is not None:
            values = h_inv(values, self.rescale_eps)
        out: np.ndarray = (values / self.reward_scale).numpy()
        return out
