"""The whitelist of environment overrides a caller or a curriculum stage may set.

Overrides are the only knobs of an environment that change from outside (``make_env(**...)``,
``CurriculumStage.env_overrides``). Each one has a type and a range; anything else is rejected
with a message naming the override and listing the allowed ones, so an LLM-written curriculum
cannot reach arbitrary constructor arguments.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from hybrid_agent.envs.families import env_family, register_ale


@dataclass(frozen=True)
class OverrideSpec:
    """Type and inclusive range of one override."""

    kind: type[int] | type[float]
    low: float
    high: float
    description: str

    def coerce(self, env_id: str, name: str, value: Any) -> int | float:
        """``value`` as ``kind`` if it has the right type and lies in range, else ValueError."""
        # bool is an int subclass; True is never meant as a mode or a step count.
        is_int = isinstance(value, int) and not isinstance(value, bool)
        if self.kind is int and not is_int:
            raise ValueError(f"env override {name!r} for {env_id} must be an int, got {value!r}")
        if self.kind is float and not (is_int or isinstance(value, float)):
            raise ValueError(f"env override {name!r} for {env_id} must be a number, got {value!r}")
        if not self.low <= value <= self.high:
            raise ValueError(
                f"env override {name!r}={value!r} for {env_id} is out of range "
                f"[{self.low:g}, {self.high:g}]"
            )
        return self.kind(value)


# Keys: "all" (every env), a family ("atari", "classic_control") or one env id.
_OVERRIDES: dict[str, dict[str, OverrideSpec]] = {
    "all": {
        "max_episode_steps": OverrideSpec(
            int, 1, 10_000_000, "Truncate episodes after this many agent steps."
        ),
    },
    "atari": {
        "repeat_action_probability": OverrideSpec(
            float, 0.0, 1.0, "Sticky actions: chance the previous action repeats."
        ),
        "mode": OverrideSpec(int, 0, 255, "Game mode (one of the game's available modes)."),
        "difficulty": OverrideSpec(
            int, 0, 255, "Game difficulty (one of the game's available difficulties)."
        ),
        "noop_max": OverrideSpec(int, 0, 30, "Most random no-ops at the start of an episode."),
    },
    "ALE/VideoPinball-v5": {
        "nudge": OverrideSpec(
            int,
            0,
            1,
            "0 = drop the nudge actions UPFIRE, RIGHTFIRE, LEFTFIRE (held, they tilt the table); "
            "1 = keep them (the default).",
        ),
    },
    "MountainCar-v0": {
        "goal_velocity": OverrideSpec(
            float, 0.0, 0.07, "Velocity the car must have at the flag (max speed is 0.07)."
        ),
    },
}
# Overrides that change an env's action or observation space: a model trained under them can
# only act in an env built with them too (the service does so from the model's metadata).
SPACE_OVERRIDES = frozenset({"nudge"})

ENV_OVERRIDES: Mapping[str, Mapping[str, OverrideSpec]] = MappingProxyType(
    {key: MappingProxyType(specs) for key, specs in _OVERRIDES.items()}
)


def allowed_overrides(env_id: str) -> dict[str, OverrideSpec]:
    """The overrides ``env_id`` accepts: those for all envs, its family and the env itself."""
    allowed = dict(ENV_OVERRIDES["all"])
    allowed.update(ENV_OVERRIDES.get(env_family(env_id), {}))
    allowed.update(ENV_OVERRIDES.get(env_id, {}))
    return allowed


def validate_overrides(env_id: str, overrides: Mapping[str, Any]) -> dict[str, int | float]:
    """Check ``overrides`` against the whitelist for ``env_id``; return them with proper types.

    Raises ValueError naming the first bad override. For Atari ``mode`` and ``difficulty`` the
    game's own list is checked (the ROM is loaded once per game to read it).
    """
    allowed = allowed_overrides(env_id)
    out: dict[str, int | float] = {}
    for name, value in overrides.items():
        if name not in allowed:
            raise ValueError(
                f"unknown env override {name!r} for {env_id}; allowed: {', '.join(sorted(allowed))}"
            )
        out[name] = allowed[name].coerce(env_id, name, value)
    for name in ("mode", "difficulty"):
        if name in out:
            available = _atari_choices(env_id)[name]
            if out[name] not in available:
                raise ValueError(
                    f"env override {name!r}={out[name]} is not available for {env_id}; "
                    f"available: {', '.join(map(str, available))}"
                )
    return out


@functools.cache
def _atari_choices(env_id: str) -> dict[str, tuple[int, ...]]:
    import gymnasium as gym

    register_ale()
    env = gym.make(env_id)
    try:
        ale = env.unwrapped.ale  # type: ignore[attr-defined]
        return {
            "mode": tuple(int(m) for m in ale.getAvailableModes()),
            "difficulty": tuple(int(d) for d in ale.getAvailableDifficulties()),
        }
    finally:
        env.close()
