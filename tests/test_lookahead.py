"""Strategy.lookahead: the contract, the checks on a copy of the game, the agent applying them."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from pydantic import ValidationError

from hybrid_agent.contracts import (
    Cadence,
    Condition,
    Lookahead,
    Strategy,
    compile_conditions,
    conditions_hold,
)
from hybrid_agent.envs import make_env
from hybrid_agent.envs.lookahead import ActionCheck

VP = "ALE/VideoPinball-v5"
NOOP, FIRE, UP, DOWN = 0, 1, 2, 5
LAUNCH = [DOWN] * 10 + [FIRE] * 3  # pull the plunger, release it
# Measured with sticky actions off and no start no-ops: holding NOOP after LAUNCH drains the
# first ball at step 1100 (between the flippers); a copy of the game sees it coming at 1085.
DRAIN_STEP = 1100
BALL_LOW = Condition(feature="ball_y", op=">=", value=140.0)


def _look(**kw: object) -> Lookahead:
    return Lookahead(when=[BALL_LOW], probe_actions=["UP"], **kw)  # type: ignore[arg-type]


def _deterministic_pinball() -> tuple[object, list[str]]:
    env = make_env(VP, seed=0, nudge=0, repeat_action_probability=0.0, noop_max=0)
    return env, list(env.unwrapped.get_action_meanings()[:6])  # type: ignore[attr-defined]


def _launch_then_noop(env: object, steps: int, check: ActionCheck | None = None) -> list[int]:
    """Lives after each step of LAUNCH then NOOP (with ``check`` from step 1050 on)."""
    env.reset(seed=0)  # type: ignore[attr-defined]
    ale = env.unwrapped.ale  # type: ignore[attr-defined]
    lives = []
    for t in range(steps):
        action = LAUNCH[t] if t < len(LAUNCH) else NOOP
        if check is not None and t >= 1050:
            action = check.apply(action, _look(), {"ball_y": float(ale.getRAM()[68])})
        env.step(action)  # type: ignore[attr-defined]
        lives.append(ale.lives())
    return lives


# ---------------------------------------------------------------------------- the contract


@pytest.mark.parametrize(
    "bad",
    [
        {"horizon": 0},
        {"horizon": 33},
        {"hold": 0},
        {"max_wait": 9},
        {"probe_actions": []},
        {"probe_actions": ["UP", "LEFT", "RIGHT", "NOOP"]},
        {"when": []},
        {"unexpected": 1},
    ],
)
def test_lookahead_bounds(bad: dict[str, object]) -> None:
    fields: dict[str, object] = {"when": [BALL_LOW], "probe_actions": ["UP"], **bad}
    with pytest.raises(ValidationError):
        Lookahead.model_validate(fields)


def test_strategy_problems_name_unknown_lookahead_actions_and_features() -> None:
    look = Lookahead(
        when=[Condition(feature="ball_z", op=">", value=1.0)],
        probe_actions=["UP", "JUMP"],
        idle_action="WAIT",
    )
    problems = Strategy(lookahead=look).problems(["NOOP", "UP"], features=["ball_y"])
    assert problems == [
        "lookahead.probe_actions: unknown action 'JUMP'",
        "lookahead.idle_action: unknown action 'WAIT'",
        "lookahead.when[0].feature: unknown feature 'ball_z'",
    ]
    assert Strategy(lookahead=_look()).problems(["NOOP", "UP"], features=["ball_y"]) == []


def test_conditions_hold_is_a_conjunction_false_on_missing_or_nan() -> None:
    compiled = compile_conditions([BALL_LOW, Condition(feature="ball_x", op="<", value=80.0)])
    assert conditions_hold(compiled, {"ball_y": 150.0, "ball_x": 10.0})
    assert not conditions_hold(compiled, {"ball_y": 139.0, "ball_x": 10.0})
    assert not conditions_hold(compiled, {"ball_y": 150.0})  # ball_x not reported
    assert not conditions_hold(compiled, {"ball_y": math.nan, "ball_x": 10.0})
    assert not conditions_hold(compiled, None)


# ---------------------------------------------------------------------------- the copy


def test_only_ale_games_can_be_copied() -> None:
    cartpole = make_env("CartPole-v1", seed=0)
    assert ActionCheck.of(cartpole, ["LEFT", "RIGHT"]) is None
    env, names = _deterministic_pinball()
    assert ActionCheck.of(env, names) is not None  # type: ignore[arg-type]


def test_unknown_lookahead_action_is_refused_when_compiled() -> None:
    env, names = _deterministic_pinball()
    check = ActionCheck(env, names)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown action"):
        check.compile(Lookahead(when=[BALL_LOW], probe_actions=["UPFIRE"]))  # dropped: nudge=0


def test_the_check_saves_a_ball_that_holding_noop_loses() -> None:
    env, names = _deterministic_pinball()
    without = _launch_then_noop(env, DRAIN_STEP + 2)
    assert without[DRAIN_STEP - 1] == without[0] and without[DRAIN_STEP] < without[0]
    check = ActionCheck(env, names)  # type: ignore[arg-type]
    with_check = _launch_then_noop(env, DRAIN_STEP + 2, check)
    assert with_check[DRAIN_STEP] == with_check[0]  # the ball is still in play
    stats = check.reset_stats()
    assert stats.checked > 0 and stats.replaced >= 1 and stats.copy_steps >= stats.checked
    assert check.stats.checked == 0  # reset


def test_trying_actions_leaves_the_real_game_and_its_sticky_actions_alone() -> None:
    """Two games with one seed and sticky actions on, fed the same actions: the one whose
    every step is also tried on a copy plays exactly as the other."""
    actions = np.random.default_rng(0).choice([NOOP, UP, DOWN, FIRE], size=400)
    screens = []
    for tried in (False, True):
        env = make_env(VP, seed=7, nudge=0)
        names = list(env.unwrapped.get_action_meanings()[:6])  # type: ignore[attr-defined]
        check = ActionCheck(env, names)
        obs, _ = env.reset(seed=7)
        frames = []
        for a in actions:
            if tried:
                check.choose(int(a), _look(horizon=4))
            obs, *_ = env.step(int(a))
            frames.append(np.asarray(obs).copy())
        screens.append(np.stack(frames))
        assert check.stats.checked == (400 if tried else 0)
    assert np.array_equal(screens[0], screens[1])


def test_a_safe_action_is_kept() -> None:
    env, names = _deterministic_pinball()
    check = ActionCheck(env, names)  # type: ignore[arg-type]
    env.reset(seed=0)  # type: ignore[attr-defined]
    for a in LAUNCH:  # the ball is on its way up: nothing is lost within 16 steps
        env.step(a)  # type: ignore[attr-defined]
    assert check.choose(DOWN, _look()) == DOWN
    assert check.apply(DOWN, None, {"ball_y": 150.0}) == DOWN  # no lookahead
    assert check.apply(DOWN, _look(), {"ball_y": 10.0}) == DOWN  # its condition false
    assert check.stats.replaced == 0


# ---------------------------------------------------------------------------- the agent


def test_run_episode_applies_the_planners_lookahead_and_reports_it() -> None:
    from hybrid_agent.agent import HybridAgent
    from hybrid_agent.executor import DQN, get_preset
    from hybrid_agent.planner import RulesPlanner

    dqn = DQN(config=get_preset("videopinball"), env_id=VP, seed=0)
    env = make_env(VP, seed=0, **dqn.env_overrides)
    records = {}
    for flag in (True, False):
        agent = HybridAgent(
            executor=dqn.executor,
            env_id=VP,
            planner=RulesPlanner(),
            cadence=Cadence(every_n=100, mode="sync"),
            explore=0.05,
            lookahead=flag,
        )
        records[flag] = agent.run_episode(env, seed=3, max_steps=400)
    look = records[True].lookahead
    assert look is not None and look.checked > 0  # the ball came low in 400 steps
    assert records[False].lookahead is None
    assert all(c.strategy.lookahead is not None for c in records[True].strategies)
    assert RulesPlanner(lookahead=False).name == "rules"
    dqn.close()


# ---------------------------------------------------------------------------- the executor's values


def _at_the_drain(env: object) -> None:
    """The deterministic game of LAUNCH then NOOP, up to a step whose NOOP the copy sees lose
    the ball (within 16 steps) while other plans keep it."""
    _launch_then_noop(env, DRAIN_STEP - 10)


def test_a_plans_leaf_is_the_observation_the_real_game_gives() -> None:
    env, names = _deterministic_pinball()
    check = ActionCheck(env, names, values=lambda obs: np.zeros(len(obs)))  # type: ignore[arg-type]
    env.reset(seed=0)  # type: ignore[attr-defined]
    for a in LAUNCH:
        env.step(a)  # type: ignore[attr-defined]
    plan = check.compile(_look(horizon=8))
    ale = env.unwrapped.ale  # type: ignore[attr-defined]
    tried = check._try(ale.cloneState(), ale.lives(), (UP, UP, UP), plan, leaf=True)
    score = 0.0
    for a in (UP, UP, UP) + (NOOP,) * 5:  # the same plan, in the real game (sticky actions off)
        obs, reward, *_ = env.step(a)  # type: ignore[attr-defined]
        score += float(reward)
    assert tried.kept and tried.score == score
    assert tried.leaf is not None and tried.leaf.dtype == np.uint8
    assert np.array_equal(tried.leaf, np.asarray(obs))


def test_the_executors_values_choose_among_the_plans_that_keep_the_ball() -> None:
    env, names = _deterministic_pinball()
    look = _look()
    plain = ActionCheck(env, names)  # type: ignore[arg-type]
    _at_the_drain(env)
    # NOOP loses the ball here. Of the plans that keep it, flipping at once (UP) scores less
    # over the horizon than waiting, so the score alone waits (measured: 200 against 1,200).
    assert plain.choose(NOOP, look) == NOOP
    assert plain.stats.hopeless == 0 and plain.stats.copy_steps > look.horizon

    seen: list[np.ndarray] = []

    def first_is_best(obs: np.ndarray) -> np.ndarray:
        seen.append(obs)
        worth = np.zeros(len(obs))
        worth[0] = 1e9  # the first plan that keeps the ball is worth most after the horizon
        return worth

    valued = ActionCheck(env, names, values=first_is_best)  # type: ignore[arg-type]
    _at_the_drain(env)
    assert valued.choose(NOOP, look) == UP
    plan = valued.compile(look)
    ale = env.unwrapped.ale  # type: ignore[attr-defined]
    state, lives = ale.cloneState(), ale.lives()
    kept = [p for p in plan.plans if valued._try(state, lives, p, plan, leaf=False).kept]
    assert kept[0][0] == UP and len(kept) >= 2
    assert len(seen) == 1 and seen[0].shape == (len(kept), 4, 84, 84)  # one batch, kept only
    assert (valued.stats.valued, valued.stats.replaced) == (1, 1)
    # equal values leave the choice to the (discounted) score
    flat = ActionCheck(env, names, values=lambda obs: np.zeros(len(obs)))  # type: ignore[arg-type]
    _at_the_drain(env)
    assert flat.choose(NOOP, look) == NOOP


def test_a_lost_try_is_kept_as_the_transitions_the_real_game_gives() -> None:
    env, names = _deterministic_pinball()
    check = ActionCheck(env, names, record_losses=True)  # type: ignore[arg-type]
    _launch_then_noop(env, DRAIN_STEP - 11)
    obs, *_ = env.step(NOOP)  # type: ignore[attr-defined]  # where _at_the_drain stops
    ale = env.unwrapped.ale  # type: ignore[attr-defined]
    lives = ale.lives()
    check.choose(NOOP, _look())  # NOOP held loses the ball here; waiting, then UP, keeps it
    assert check.stats.hopeless == 0
    losses = check.take_losses(np.asarray(obs))
    assert losses and check.take_losses(np.asarray(obs)) == []  # taken once
    assert all(steps[-1].life_lost and len(steps) <= 16 for steps in losses)
    own = losses[0]  # the executor's action held: NOOP throughout
    assert [step.action for step in own] == [NOOP] * len(own)
    assert np.array_equal(own[0].obs, np.asarray(obs))
    for step in own:  # the same steps in the real game (sticky actions off) give the same
        real_obs, reward, *_ = env.step(NOOP)  # type: ignore[attr-defined]
        assert np.array_equal(step.next_obs, np.asarray(real_obs)) and step.reward == reward
    assert ale.lives() < lives
    quiet = ActionCheck(env, names)  # type: ignore[arg-type]
    env.reset(seed=0)  # type: ignore[attr-defined]
    assert quiet.take_losses(np.zeros((4, 84, 84), np.uint8)) == []  # off unless asked


def test_values_need_make_envs_observations() -> None:
    env = make_env(VP, seed=0, nudge=0)
    from gymnasium.wrappers import FlattenObservation

    flat = FlattenObservation(env)
    with pytest.raises(ValueError, match="make_env's observations"):
        ActionCheck(flat, ["NOOP"] * 6, values=lambda obs: np.zeros(len(obs)))
    assert ActionCheck(flat, [str(i) for i in range(6)]) is not None  # no values: any shape
    with pytest.raises(ValueError, match="record_losses: need make_env's observations"):
        ActionCheck(flat, [str(i) for i in range(6)], record_losses=True)


# ---------------------------------------------------------------------------- in training


def _pinball_dqn(train_lookahead: bool, losses: bool = False, buffer: int = 2_000) -> object:
    from hybrid_agent.executor import DQN, load_config

    config = load_config(
        {
            "preset": "videopinball",
            "buffer_size": buffer,
            "learning_starts": 10_000,  # no update: only what is stored matters here
            "guide_margin": 0.8,
            "train_lookahead": train_lookahead,
            "train_lookahead_losses": losses,
        }
    )
    return DQN(config=config, env_id=VP, seed=0, env_overrides={"nudge": 0})


def _learn(dqn: object, steps: int) -> None:
    from hybrid_agent.planner import RulesPlanner
    from hybrid_agent.training.strategist import PlanningStrategist

    strategist = PlanningStrategist.for_dqn(
        dqn,  # type: ignore[arg-type]
        RulesPlanner(),
        cadence=Cadence(every_n=100, mode="sync"),
    )
    try:
        dqn.learn(steps, strategist=strategist)  # type: ignore[attr-defined]
    finally:
        strategist.close()


def test_training_can_take_and_teach_the_actions_the_copy_chooses(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the real copy: the rules planner's lookahead is checked on the training game
    dqn = _pinball_dqn(True)
    _learn(dqn, 1_500)
    stats = dqn.lookahead_stats  # type: ignore[attr-defined]
    assert stats is not None and stats.checked > 0 and stats.copy_steps >= stats.checked
    dqn.close()  # type: ignore[attr-defined]
    off = _pinball_dqn(False)
    _learn(off, 300)
    assert off.lookahead_stats is None  # type: ignore[attr-defined]
    off.close()  # type: ignore[attr-defined]

    # what is stored: a copy that always answers RIGHT makes every checked step a RIGHT,
    # taught as the guide; the other steps keep the executor's action and the rules' guide
    replaced: list[int] = []

    def always_right(self: ActionCheck, action: int, look: object, features: object) -> int:
        replaced.append(action)
        return 3  # RIGHT

    monkeypatch.setattr(ActionCheck, "apply", always_right)
    dqn = _pinball_dqn(True)
    _learn(dqn, 600)
    sample = dqn.replay.sample(500)  # type: ignore[attr-defined]
    dqn.close()  # type: ignore[attr-defined]
    assert replaced and any(a != 3 for a in replaced)
    assert sample.guides is not None
    assert np.all(sample.guides[sample.actions != 3] != 3)
    assert np.all(sample.guides[sample.guides == 3] == sample.actions[sample.guides == 3])
    assert np.mean(sample.actions == 3) > 0.5  # the strategies hold throughout training


def test_training_says_when_its_lookahead_or_guide_margin_can_do_nothing() -> None:
    from hybrid_agent.executor import DQN, load_config

    dqn = _pinball_dqn(True)
    with pytest.warns(UserWarning, match="no strategist") as caught:
        dqn.learn(5)  # type: ignore[attr-defined]
    assert "guide_margin=0.8" in str(caught[0].message)
    assert "train_lookahead" in str(caught[0].message)
    assert dqn.lookahead_stats is None  # type: ignore[attr-defined]
    with warnings.catch_warnings():  # with strategies on an Atari game, all is in use
        warnings.simplefilter("error")
        _learn(_pinball_dqn(True), 5)
    cart = DQN(
        config=load_config({"preset": "cartpole", "train_lookahead": True}),
        env_id="CartPole-v1",
        seed=0,
    )
    with pytest.warns(UserWarning, match="not an ALE game"):
        _learn(cart, 5)


def test_training_stores_the_copys_lost_tries_as_episodes_of_their_own(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    taken: list[list[object]] = []
    original = ActionCheck.take_losses

    def spy(self: ActionCheck, obs: np.ndarray) -> list[list[object]]:
        losses = original(self, obs)
        taken.extend(losses)  # type: ignore[arg-type]
        return losses  # type: ignore[return-value]

    monkeypatch.setattr(ActionCheck, "take_losses", spy)
    dqn = _pinball_dqn(True, losses=True, buffer=5_000)
    _learn(dqn, 1_500)
    replay = dqn.replay  # type: ignore[attr-defined]
    stored = sum(len(steps) for steps in taken)
    assert taken and dqn.copy_transitions == stored  # type: ignore[attr-defined]
    assert dqn.num_timesteps == 1_500  # type: ignore[attr-defined]  # env steps only
    assert len(replay) == 1_500 + stored
    # each lost try ends terminal there (terminal_on_life_loss), beside the real lost lives
    terminals = int(replay._terminated[: len(replay)].sum())
    assert terminals >= len(taken)
    sample = replay.sample(200)  # the real and the copy's steps sample together
    assert sample.obs.shape == (200, 4, 84, 84)
    dqn.close()  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="needs train_lookahead"):
        _pinball_dqn(False, losses=True)
