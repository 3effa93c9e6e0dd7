"""Which environments we support, by family, and what we know about each one statically."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from hybrid_agent.contracts import EnvFamily


@dataclass(frozen=True)
class ClassicControlGame:
    """Names for one Gymnasium classic-control env (its spaces carry no names)."""

    action_names: tuple[str, ...]
    feature_names: tuple[str, ...]
    description: str


CLASSIC_CONTROL: dict[str, ClassicControlGame] = {
    "CartPole-v1": ClassicControlGame(
        action_names=("LEFT", "RIGHT"),
        feature_names=("cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"),
        description=(
            "CartPole-v1: push a cart left or right to keep a pole upright; +1 per step, "
            "terminates when the pole tilts past 12 degrees or the cart leaves the track; "
            "500-step cap."
        ),
    ),
    "MountainCar-v0": ClassicControlGame(
        action_names=("LEFT", "NOOP", "RIGHT"),
        feature_names=("position", "velocity"),
        description=(
            "MountainCar-v0: drive an underpowered car up a hill by rocking back and forth; "
            "-1 per step, terminates at position >= 0.5 (the flag); 200-step cap. "
            "Position in [-1.2, 0.6], velocity in [-0.07, 0.07]."
        ),
    ),
    "Acrobot-v1": ClassicControlGame(
        action_names=("TORQUE_NEG", "TORQUE_ZERO", "TORQUE_POS"),
        feature_names=(
            "cos_theta1",
            "sin_theta1",
            "cos_theta2",
            "sin_theta2",
            "theta1_dot",
            "theta2_dot",
        ),
        description=(
            "Acrobot-v1: swing a two-link pendulum by torque on the middle joint until the tip "
            "rises above the bar; -1 per step; 500-step cap."
        ),
    ),
}

ATARI_PREFIX = "ALE/"

# What a planner cannot guess from action names alone (checked by playing the game).
ATARI_NOTES: dict[str, str] = {
    "ALE/VideoPinball-v5": (
        "The ball waits in the plunger lane until DOWN (pull the plunger) and then an action "
        "with FIRE (release) launch it, also after each lost ball; LEFT/RIGHT raise the "
        "flippers."
    ),
}


def env_family(env_id: str) -> EnvFamily:
    """``"atari"`` for ``ALE/<Game>-v5`` ids, ``"classic_control"`` for the supported ones."""
    if env_id.startswith(ATARI_PREFIX):
        return "atari"
    if env_id in CLASSIC_CONTROL:
        return "classic_control"
    raise ValueError(
        f"unsupported env id {env_id!r}; use ALE/<Game>-v5 or one of {', '.join(CLASSIC_CONTROL)}"
    )


def action_names(env: gym.Env[Any, Any]) -> list[str]:
    """Names of ``env``'s discrete actions, index by index.

    ALE action meanings for Atari (``NOOP``, ``FIRE``, ``UPFIRE`` ...), our names for the
    supported classic-control envs, and ``get_action_meanings()`` for any other env that has
    it (the ALE convention, so custom envs can name their actions the same way).
    """
    try:  # a DropActions wrapper names the actions it kept
        kept: list[str] = env.get_wrapper_attr("kept_action_names")
        return list(kept)
    except AttributeError:
        pass
    base = env.unwrapped
    meanings = getattr(base, "get_action_meanings", None)
    if meanings is not None:
        return list(meanings())
    env_id = base.spec.id if base.spec is not None else None
    if env_id is not None:  # gymnasium.make("hybrid_agent/CartPole-v1") renames the spec
        env_id = env_id.removeprefix("hybrid_agent/")
    if env_id in CLASSIC_CONTROL:
        return list(CLASSIC_CONTROL[env_id].action_names)
    raise ValueError(
        f"no action names known for env {env_id or type(base).__name__!r}; give it a "
        f"get_action_meanings() method or pass the names explicitly"
    )


@functools.cache
def register_ale() -> None:
    """Register the ALE/* ids with Gymnasium, once, on first use (importing ale_py is slow)."""
    import ale_py
    import gymnasium as gym

    gym.register_envs(ale_py)
