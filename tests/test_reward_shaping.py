"""RewardShapingWrapper: exact arithmetic of every term, and the raw reward kept apart."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from hybrid_agent.contracts import RewardSpec, RewardTerm
from hybrid_agent.envs import LifeLossInfo, RewardShapingWrapper, describer_for, make_env

# One scripted step: (reward, x after the step, lives after the step, terminated, truncated).
Step = tuple[float, float, int, bool, bool]


class Scripted(gym.Env[np.ndarray, Any]):
    """Plays back a script; the observation is ``[x]``. Actions: NOOP, JUMP, DUCK."""

    observation_space = spaces.Box(-1e6, 1e6, (1,), np.float32)
    action_space = spaces.Discrete(3)

    def __init__(self, script: list[Step], *, start_x: float = 1.0, lives: int = 3) -> None:
        self.script = script
        self.start_x = start_x
        self.start_lives = lives
        self._t = 0

    def get_action_meanings(self) -> list[str]:
        return ["NOOP", "JUMP", "DUCK"]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        self._t = 0
        return np.array([self.start_x], np.float32), {"lives": self.start_lives}

    def step(self, action: int) -> Any:
        reward, x, lives, terminated, truncated = self.script[self._t]
        self._t += 1
        return np.array([x], np.float32), reward, terminated, truncated, {"lives": lives}


class XDescriber:
    @property
    def feature_names(self) -> list[str]:
        return ["x"]

    def features(self, env: gym.Env[Any, Any], obs: Any) -> dict[str, float]:
        return {"x": float(obs[0])}


def shaped(script: list[Step], spec: RewardSpec, actions: list[int], **kw: Any) -> list[Any]:
    """Rewards and infos of one scripted episode under ``spec``."""
    env = RewardShapingWrapper(LifeLossInfo(Scripted(script, **kw)), spec, XDescriber())
    env.reset()
    out = []
    for a in actions:
        _, reward, _, _, info = env.step(a)
        out.append((reward, info))
    return out


def spec(*terms: RewardTerm, **kw: Any) -> RewardSpec:
    return RewardSpec(terms=list(terms), **kw)


def test_empty_spec_passes_the_reward_through() -> None:
    script: list[Step] = [(2.0, 0, 3, False, False), (-1.0, 0, 3, False, False)]
    for reward, info in shaped(script, spec(), [0, 1]):
        assert reward == info["raw_reward"] == info["shaped_reward"]
    assert [r for r, _ in shaped(script, spec(), [0, 1])] == [2.0, -1.0]


def test_every_term_with_exact_numbers() -> None:
    recipe = spec(
        RewardTerm(signal="env_reward", weight=0.5),
        RewardTerm(signal="env_reward", weight=0.25),  # scales add up: 0.75
        RewardTerm(signal="step", weight=-0.01),
        RewardTerm(signal="action", weight=2.0, action="JUMP"),
        RewardTerm(signal="action", weight=1.0, action="JUMP"),  # 3.0 per JUMP
        RewardTerm(signal="life_lost", weight=-100.0),
        RewardTerm(signal="terminal", weight=-10.0),
    )
    script: list[Step] = [
        (4.0, 0, 3, False, False),  # JUMP: 0.75*4 - 0.01 + 3
        (0.0, 0, 2, False, False),  # NOOP, a life lost: -0.01 - 100
        (2.0, 0, 1, False, False),  # DUCK, another life: 1.5 - 0.01 - 100
        (2.0, 0, 1, True, False),  # DUCK, terminated: 1.5 - 0.01 - 10
    ]
    out = shaped(script, recipe, [1, 0, 2, 2])
    assert [r for r, _ in out] == pytest.approx([5.99, -100.01, -98.51, -8.51], abs=1e-12)
    assert [info["raw_reward"] for _, info in out] == [4.0, 0.0, 2.0, 2.0]
    assert [info["life_lost"] for _, info in out] == [False, True, True, False]
    assert all(info["shaped_reward"] == r for r, info in out)


def test_actions_given_as_numpy_ints_are_recognised() -> None:
    recipe = spec(RewardTerm(signal="action", weight=1.5, action="DUCK"))
    script: list[Step] = [(0.0, 0, 3, False, False)] * 2
    out = shaped(script, recipe, [np.int64(2), np.int64(1)])  # type: ignore[list-item]
    assert [r for r, _ in out] == [1.5, 0.0]


def test_potential_terms_terminated_vs_truncated() -> None:
    recipe = spec(
        RewardTerm(signal="potential", weight=1.5, feature="x"),
        RewardTerm(signal="potential", weight=0.5, feature="x"),  # same feature: weights add
        gamma=0.9,
    )
    # phi(s0) = 1 is read at reset; then x = 3, then x = 6.
    ended: list[Step] = [(0.0, 3, 3, False, False), (0.0, 6, 3, True, False)]
    cut: list[Step] = [(0.0, 3, 3, False, False), (0.0, 6, 3, False, True)]
    first = 2 * (0.9 * 3 - 1)  # 3.4
    assert [r for r, _ in shaped(ended, recipe, [0, 0])] == pytest.approx(
        [first, 2 * (0.0 - 3)],
        abs=1e-12,  # phi(s') = 0 at termination
    )
    assert [r for r, _ in shaped(cut, recipe, [0, 0])] == pytest.approx(
        [first, 2 * (0.9 * 6 - 3)],
        abs=1e-12,  # truncation: s' is a real state, not zeroed
    )


def test_potential_of_the_first_state_is_taken_at_each_reset() -> None:
    recipe = spec(RewardTerm(signal="potential", weight=1.0, feature="x"), gamma=1.0)
    inner = Scripted([(0.0, 5, 3, True, False)], start_x=1.0)
    env = RewardShapingWrapper(inner, recipe, XDescriber())
    env.reset()
    inner.start_x = 4.0  # the next episode starts elsewhere
    env.reset()
    _, reward, *_ = env.step(0)
    assert reward == pytest.approx(0.0 - 4.0)


def test_potential_shaping_telescopes_over_an_episode() -> None:
    # With gamma = 1 the shaping terms of a terminated episode sum to -w * phi(s0).
    rng = np.random.default_rng(0)
    xs = rng.integers(-50, 50, size=40).astype(float)
    script: list[Step] = [(0.0, float(x), 3, False, False) for x in xs]
    script[-1] = (0.0, float(xs[-1]), 3, True, False)
    recipe = spec(RewardTerm(signal="potential", weight=0.5, feature="x"), gamma=1.0)
    total = sum(r for r, _ in shaped(script, recipe, [0] * len(xs), start_x=7.0))
    assert total == pytest.approx(-0.5 * 7.0, abs=1e-9)


def test_terminal_fires_on_termination_only() -> None:
    recipe = spec(RewardTerm(signal="terminal", weight=-10.0))
    ended: list[Step] = [(1.0, 0, 3, False, False), (1.0, 0, 3, True, False)]
    cut: list[Step] = [(1.0, 0, 3, False, False), (1.0, 0, 3, False, True)]
    assert [r for r, _ in shaped(ended, recipe, [0, 0])] == [1.0, -9.0]
    assert [r for r, _ in shaped(cut, recipe, [0, 0])] == [1.0, 1.0]


def test_clip_bounds_the_shaped_reward_but_not_the_raw_one() -> None:
    recipe = spec(RewardTerm(signal="step", weight=0.25), clip=1.0)
    script: list[Step] = [(5.0, 0, 3, False, False), (-5.0, 0, 3, False, False)]
    script.append((0.5, 0, 3, False, False))
    out = shaped(script, recipe, [0, 0, 0])
    assert [r for r, _ in out] == [1.0, -1.0, 0.75]
    assert [info["raw_reward"] for _, info in out] == [5.0, -5.0, 0.5]


def test_stacked_wrappers_keep_the_game_reward_in_info() -> None:
    inner = RewardShapingWrapper(
        Scripted([(2.0, 0, 3, False, False)]), spec(RewardTerm(signal="env_reward", weight=2.0))
    )
    outer = RewardShapingWrapper(inner, spec(RewardTerm(signal="env_reward", weight=3.0)))
    outer.reset()
    _, reward, _, _, info = outer.step(0)
    assert reward == 12.0 and info["shaped_reward"] == 12.0
    assert info["raw_reward"] == 2.0  # never overwritten by a shaped value


@pytest.mark.parametrize(
    ("terms", "message"),
    [
        ([RewardTerm(signal="action", weight=1.0, action="FIRE")], r"terms\[0\].action.*'FIRE'"),
        (
            [
                RewardTerm(signal="step", weight=1.0),
                RewardTerm(signal="potential", weight=1.0, feature="ball_y"),
            ],
            r"terms\[1\].feature.*'ball_y'",
        ),
    ],
)
def test_spec_is_checked_against_the_env(terms: list[RewardTerm], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RewardShapingWrapper(Scripted([]), RewardSpec(terms=terms), XDescriber())


def test_potential_needs_a_describer_and_action_terms_need_names() -> None:
    recipe = spec(RewardTerm(signal="potential", weight=1.0, feature="x"))
    with pytest.raises(ValueError, match=r"terms\[0\].*needs a describer"):
        RewardShapingWrapper(Scripted([]), recipe)

    class Nameless(gym.Env[np.ndarray, Any]):
        observation_space = spaces.Box(0, 1, (1,), np.float32)
        action_space = spaces.Discrete(2)

    jump = spec(RewardTerm(signal="action", weight=1.0, action="JUMP"))
    with pytest.raises(ValueError, match="no action names known"):
        RewardShapingWrapper(Nameless(), jump)
    wrapped = RewardShapingWrapper(Nameless(), jump, action_names=["STAY", "JUMP"])
    assert wrapped.reward_spec == jump


def test_make_env_applies_the_spec_on_cartpole() -> None:
    recipe = spec(
        RewardTerm(signal="step", weight=-0.5), RewardTerm(signal="terminal", weight=-10.0)
    )
    env = make_env("CartPole-v1", seed=0, reward_spec=recipe)
    env.reset(seed=0)
    terminated = truncated = False
    rewards = []
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert info["raw_reward"] == 1.0
        rewards.append(reward)
    assert terminated
    assert rewards[:-1] == [0.5] * (len(rewards) - 1) and rewards[-1] == -9.5


def test_make_env_potential_on_mountain_car_position() -> None:
    recipe = spec(RewardTerm(signal="potential", weight=10.0, feature="position"), gamma=0.99)
    env = make_env("MountainCar-v0", seed=0, reward_spec=recipe)
    obs, _ = env.reset(seed=0)
    before = float(obs[0])
    for _ in range(50):
        obs, reward, *_, info = env.step(2)
        after = float(obs[0])
        assert info["raw_reward"] == -1.0
        assert reward == pytest.approx(-1.0 + 10.0 * (0.99 * after - before), abs=1e-9)
        before = after


def test_make_env_life_loss_penalty_on_video_pinball() -> None:
    recipe = spec(RewardTerm(signal="life_lost", weight=-100.0))
    env = make_env("ALE/VideoPinball-v5", seed=5, reward_spec=recipe)  # loses a ball early
    env.reset(seed=5)
    for _ in range(1000):
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == info["raw_reward"] - 100.0 * info["life_lost"]
        if info["life_lost"]:
            break
    else:
        pytest.fail("no life lost in 1000 random steps")


def test_describer_for_plugs_into_the_wrapper() -> None:
    base = gym.make("MountainCar-v0")
    recipe = spec(RewardTerm(signal="potential", weight=1.0, feature="velocity"))
    env = RewardShapingWrapper(base, recipe, describer_for("MountainCar-v0"))
    obs, _ = env.reset(seed=1)
    after, reward, *_, info = env.step(0)
    assert info["raw_reward"] == -1.0
    assert reward == pytest.approx(-1.0 + 0.99 * float(after[1]) - float(obs[1]), abs=1e-9)
    assert float(after[1]) != float(obs[1])  # the velocity changed: the term is not zero


def test_combined_specs_keep_every_distinct_term_and_the_first_weight() -> None:
    nudge = RewardTerm(signal="action", action="LEFTFIRE", weight=-50.0)
    life = RewardTerm(signal="life_lost", weight=-100.0)
    first = RewardSpec(terms=[nudge], clip=500.0, rationale="nudges")
    second = RewardSpec(
        terms=[RewardTerm(signal="action", action="LEFTFIRE", weight=-1.0), life],
        clip=100.0,
        gamma=0.5,
        rationale="lives",
    )
    both = first.combined(second)
    assert both.terms == [nudge, life]  # the duplicate LEFTFIRE term keeps -50
    assert both.clip == 100.0 and both.gamma == 0.99 and both.rationale == "nudges; lives"
    assert RewardSpec().combined(first).terms == [nudge]


def test_combining_past_the_term_limit_raises() -> None:
    many = RewardSpec(terms=[RewardTerm(signal="step", weight=-1.0)] * 16)
    with pytest.raises(ValueError, match="16"):
        many.combined(RewardSpec(terms=[RewardTerm(signal="terminal", weight=-1.0)]))
