"""Every env `make_env` builds is a well-behaved Gymnasium env: Gymnasium's and SB3's checkers
pass on each supported family, shaped and unshaped (the wrappers record their constructor
arguments, so `env.spec` can rebuild the stack)."""

from __future__ import annotations

import warnings
from typing import Any

import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env

from hybrid_agent.contracts import RewardSpec, RewardTerm
from hybrid_agent.envs import make_env

SHAPED = RewardSpec(
    terms=[RewardTerm(signal="life_lost", weight=-1.0), RewardTerm(signal="step", weight=-0.01)]
)
CASES: list[tuple[str, dict[str, Any]]] = [
    ("CartPole-v1", {}),
    ("MountainCar-v0", {}),
    ("Acrobot-v1", {}),
    ("ALE/VideoPinball-v5", {}),
    ("ALE/VideoPinball-v5", {"nudge": 0}),
    ("ALE/Breakout-v5", {}),
]


@pytest.mark.parametrize("shaped", [False, True], ids=["raw", "shaped"])
@pytest.mark.parametrize(("env_id", "overrides"), CASES, ids=[f"{e}{o}" for e, o in CASES])
def test_gymnasium_and_sb3_checkers_pass(
    env_id: str, overrides: dict[str, Any], shaped: bool
) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = make_env(env_id, reward_spec=SHAPED if shaped else None, **overrides)
    with warnings.catch_warnings():
        # Both checkers advise checking the unwrapped env; the wrapped one is what we ship.
        warnings.simplefilter("ignore", UserWarning)
        gymnasium_check_env(env, skip_render_check=True)
        sb3_checker.check_env(env, warn=False)
    assert env.spec is not None and env.spec.additional_wrappers  # the stack is recorded
    env.close()
