"""State describers: an observation (or the emulator's RAM) as named numeric features.

The planner reads these features (rules and prompts name them), and potential-based reward
shaping uses them as ``phi(s)``. A describer runs on every agent step, so ``features`` does no
work beyond filling one dict. An instance keeps a small scratch buffer: use one per env.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from hybrid_agent.envs.families import CLASSIC_CONTROL, env_family


@runtime_checkable
class Describer(Protocol):
    """Names the features it returns and computes them for the env's current state."""

    @property
    def feature_names(self) -> list[str]: ...

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]: ...


class AtariDescriber:
    """Any Atari game: lives left and the emulator frame number within the episode.

    ``frame`` counts emulator frames (4 per agent step with our frame skip), including the
    random no-ops and the FIRE press at reset.
    """

    @property
    def feature_names(self) -> list[str]:
        return ["lives", "frame"]

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]:
        ale = env.unwrapped.ale  # type: ignore[attr-defined]
        return {"lives": float(ale.lives()), "frame": float(ale.getEpisodeFrameNumber())}


def _bcd(ram: np.ndarray, index: int) -> int:
    byte = int(ram[index])  # a Python int: uint8 arithmetic would overflow
    return (byte >> 4) * 10 + (byte & 0x0F)


class VideoPinballDescriber:
    """Video Pinball from the 128-byte RAM (AtariARI annotations, checked empirically).

    - ``ball_x``, ``ball_y``: bytes 67 and 68 (raw coordinates). The ball rests at
      (149, 132) in the plunger lane until DOWN (pull the plunger) and then an action with
      FIRE (release) launch it; FIRE alone does not.
    - ``left_flipper_y``, ``right_flipper_y``: bytes 98 and 102 (raw values that rise while the
      flipper is raised: left 0 down / 48 up, right 128 down / 176 up).
    - ``score``: the displayed score, packed BCD, two digits per byte: byte 48 holds the ones
      and tens, byte 50 the hundreds and thousands, byte 52 the ten- and hundred-thousands
      (the same bytes ALE reads for the reward; up to 999,999). Equals the episode's summed
      raw reward.
    - ``lives``, ``frame``: as for every Atari game.
    """

    def __init__(self) -> None:
        self._ram = np.zeros(128, dtype=np.uint8)

    @property
    def feature_names(self) -> list[str]:
        return ["ball_x", "ball_y", "left_flipper_y", "right_flipper_y", "score", "lives", "frame"]

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]:
        ale = env.unwrapped.ale  # type: ignore[attr-defined]
        ale.getRAM(self._ram)  # fills the buffer in place: no allocation per step
        ram = self._ram
        return {
            "ball_x": float(ram[67]),
            "ball_y": float(ram[68]),
            "left_flipper_y": float(ram[98]),
            "right_flipper_y": float(ram[102]),
            "score": float(_bcd(ram, 48) + 100 * _bcd(ram, 50) + 10_000 * _bcd(ram, 52)),
            "lives": float(ale.lives()),
            "frame": float(ale.getEpisodeFrameNumber()),
        }


class ClassicControlDescriber:
    """The components of a classic-control observation vector, by name."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self._names = names

    @property
    def feature_names(self) -> list[str]:
        return list(self._names)

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]:
        return dict(zip(self._names, np.asarray(obs).tolist(), strict=True))


def describer_for(env_id: str) -> Describer:
    """A fresh describer for ``env_id`` (ValueError for ids outside the supported families)."""
    if env_family(env_id) == "classic_control":
        return ClassicControlDescriber(CLASSIC_CONTROL[env_id].feature_names)
    if env_id.removeprefix("ALE/").startswith("VideoPinball-"):
        return VideoPinballDescriber()
    return AtariDescriber()
