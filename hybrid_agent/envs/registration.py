"""Gymnasium ids for the envs the executor trains on, for SB3, CleanRL and RL-Zoo users.

    import gymnasium as gym
    env = gym.make("hybrid_agent.envs.registration:hybrid_agent/VideoPinball-v5")
    # or: import hybrid_agent.envs.registration; gym.make("hybrid_agent/VideoPinball-v5")

``hybrid_agent/<Game>-v5`` (every ``ALE/<Game>-v5`` that ale-py ships) and
``hybrid_agent/CartPole-v1``, ``hybrid_agent/MountainCar-v0``, ``hybrid_agent/Acrobot-v1``
build ``make_env(<the plain id>, **overrides)``: the same preprocessing, spaces and ``info``
keys. Gymnasium adds its usual ``OrderEnforcing`` and ``PassiveEnvChecker`` outside, and
``gym.make(..., key=value)`` passes ``make_env``'s keywords and whitelisted overrides through.

``hybrid_agent/VideoPinball-v5`` is the variant the ``videopinball`` preset trains on and the
shipped model was trained on: ``nudge=0``, six actions without UPFIRE/RIGHTFIRE/LEFTFIRE
(held, they tilt the table). ``gym.make("hybrid_agent/VideoPinball-v5", nudge=1)`` gives
all nine.

Gymnasium 1.x has no plugin entry points (``load_plugin_envs`` went in 1.0), so nothing
registers these at ``import gymnasium``: importing this module does, as importing ``ale_py``
registers ``ALE/*``. Hence the ``"module:id"`` form above, which Gymnasium imports for you.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from hybrid_agent.envs.families import ATARI_PREFIX, CLASSIC_CONTROL, register_ale

NAMESPACE = "hybrid_agent"
ENTRY_POINT = "hybrid_agent.envs.factory:make_env"  # a string: make_env loads on first make
# The space-changing overrides (SPACE_OVERRIDES) each registered id bakes in: the videopinball
# preset's env overrides, as in the shipped model's meta.json (both checked by the tests).
REGISTERED_OVERRIDES: dict[str, dict[str, Any]] = {"ALE/VideoPinball-v5": {"nudge": 0}}


def registered_id(env_id: str) -> str:
    """``ALE/VideoPinball-v5`` -> ``hybrid_agent/VideoPinball-v5``; ``CartPole-v1`` likewise."""
    return f"{NAMESPACE}/{env_id.removeprefix(ATARI_PREFIX)}"


def supported_env_ids() -> list[str]:
    """The plain ids that get a ``hybrid_agent/`` twin: ALE's v5 games, then classic control."""
    register_ale()
    atari = sorted(
        spec.id for spec in gym.registry.values() if spec.namespace == "ALE" and spec.version == 5
    )
    return [*atari, *CLASSIC_CONTROL]


def register_envs() -> None:
    """Register every ``hybrid_agent/`` id that is not registered yet (safe to call again)."""
    for env_id in supported_env_ids():
        new_id = registered_id(env_id)
        if new_id in gym.registry:
            continue  # registering twice would only log Gymnasium's "overriding" warning
        base = gym.registry[env_id]
        gym.register(
            id=new_id,
            entry_point=ENTRY_POINT,
            reward_threshold=base.reward_threshold,
            nondeterministic=base.nondeterministic,
            # make_env keeps the base id's own cap (ALE's 108,000 frames, CartPole's 500 steps);
            # a second TimeLimit here would only duplicate it.
            max_episode_steps=None,
            kwargs={"env_id": env_id, **REGISTERED_OVERRIDES.get(env_id, {})},
        )


register_envs()
