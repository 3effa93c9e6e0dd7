"""Each detector fires on a constructed episode with its failure and stays quiet without it."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_agent.analysis.detectors import (
    Thresholds,
    detect_action_collapse,
    detect_below_baseline,
    detect_early_death,
    detect_loops,
    detect_planner_fallbacks,
    detect_q_overestimation,
    detect_reward_drought,
    detect_strategy_no_effect,
    discounted_returns,
    run_detectors,
    runs,
)
from hybrid_agent.analysis.digest import digest
from hybrid_agent.contracts import STEP_ARRAYS, EpisodeRecord, PlannerCall, Strategy, StrategyChange

NAMES = ["NOOP", "FIRE", "UP", "DOWN"]


def record(
    n: int = 500,
    *,
    seed: int = 0,
    env_id: str = "ALE/VideoPinball-v5",
    truncated: bool = False,
    strategies: list[StrategyChange] | None = None,
    calls: list[PlannerCall] | None = None,
    features: dict[str, np.ndarray] | None = None,
    **arrays: np.ndarray,
) -> EpisodeRecord:
    """A healthy-looking episode by default: varied actions, regular reward, unique hashes."""
    rng = np.random.default_rng(seed)
    rewards = np.where(np.arange(n) % 10 == 0, 10.0, 0.0)
    g = discounted_returns(rewards, 0.99)
    steps = {
        "actions": rng.integers(0, len(NAMES), n),
        "rewards": rewards,
        "shaped_rewards": rewards,
        "lives": np.full(n, 3),
        "q_max": g + 1.0,
        "q_mean": g,
        "q_taken": g + rng.normal(0, 0.5, n),
        "obs_hash": rng.integers(1, 2**63, n, dtype=np.uint64),
    }
    steps.update(arrays)
    return EpisodeRecord(
        env_id=env_id,
        model="m",
        planner="rules",
        seed=seed,
        steps={k: np.asarray(v).astype(STEP_ARRAYS[k]) for k, v in steps.items()},
        features=features or {},
        action_names=list(NAMES),
        terminated=not truncated,
        truncated=truncated,
        strategies=strategies or [],
        planner_calls=calls or [],
    )


def test_runs_and_discounted_returns() -> None:
    assert runs(np.array([1, 1, 0, 1, 0, 0, 1], dtype=bool)) == [(0, 2), (3, 4), (6, 7)]
    assert runs(np.zeros(3, dtype=bool)) == []
    np.testing.assert_allclose(discounted_returns(np.array([1.0, 0.0, 2.0]), 0.5), [1.5, 1.0, 2.0])


def test_healthy_episode_is_quiet() -> None:
    assert run_detectors([record()]) == []


# --------------------------------------------------------------------------- action collapse


def test_action_collapse_fires_on_one_action() -> None:
    rec = record(actions=np.ones(500, dtype=int))
    [f] = detect_action_collapse(rec, "ep1")
    assert f.kind == "action_collapse" and f.severity == "critical"
    assert "FIRE" in f.summary and "100%" in f.summary
    ev = f.evidence[0]
    assert ev.episode_id == "ep1" and ev.metrics["entropy_ratio"] == 0.0
    assert ev.metrics["unused_actions"] == 3 and (ev.step_start, ev.step_end) == (0, 499)


def test_action_collapse_reports_an_unused_action_in_a_long_episode() -> None:
    actions = np.random.default_rng(1).integers(0, 3, 400)  # DOWN never taken
    [f] = detect_action_collapse(record(400, actions=actions))
    assert f.severity == "info" and "DOWN" in f.summary
    # too short to expect every action (< 20 steps per action): quiet
    assert detect_action_collapse(record(40, actions=actions[:40])) == []


def test_action_collapse_quiet_on_varied_actions() -> None:
    assert detect_action_collapse(record()) == []


# --------------------------------------------------------------------------- early death


def test_early_death_fires_when_a_life_ends_soon_after_its_start() -> None:
    lives = np.full(1000, 0)
    lives[:60] = 3  # life 1: steps 0..60, lost at step 60
    lives[60:500] = 2  # lives 2 and 3: long
    lives[500:900] = 1
    [f] = detect_early_death(record(1000, lives=lives), "e")
    assert f.kind == "early_death" and f.severity == "warning"  # 1 of 3 losses early
    [ev] = f.evidence
    assert (ev.step_start, ev.step_end) == (0, 60) and ev.metrics["life_steps"] == 61
    assert "1 of 3 lives" in f.summary


def test_early_death_critical_when_most_lives_are_short() -> None:
    lives = np.concatenate([np.full(50, 3), np.full(50, 2), np.full(50, 1), np.full(1, 0)])
    [f] = detect_early_death(record(151, lives=lives))
    assert f.severity == "critical" and len(f.evidence) == 3


def test_early_death_quiet_on_long_lives_and_games_without_lives() -> None:
    lives = np.concatenate([np.full(400, 3), np.full(400, 2)])
    assert detect_early_death(record(800, lives=lives)) == []
    assert detect_early_death(record(100, lives=np.full(100, -1))) == []


# --------------------------------------------------------------------------- reward drought


def test_reward_drought_fires_on_a_long_zero_stretch() -> None:
    rewards = np.zeros(500)
    rewards[:50:10] = 5.0  # rewards only in steps 0..40
    [f] = detect_reward_drought(record(rewards=rewards, shaped_rewards=rewards), "d")
    ev = f.evidence[0]
    assert (ev.step_start, ev.step_end) == (41, 499)
    assert ev.metrics["drought_steps"] == 459 and f.severity == "warning"
    assert "41-499" in f.summary


def test_a_tilted_drought_names_the_dominant_action_and_the_tilt() -> None:
    n = 600
    rewards = np.zeros(n)
    rewards[:100:10] = 100.0  # scoring stops at step 91
    actions = np.zeros(n, dtype=np.int64)
    actions[91:] = NAMES.index("UP")  # one action dominates the drought ...
    tilted = np.zeros(n, dtype=np.float32)
    tilted[120:] = 1.0  # ... and the table is tilted for most of it
    rec = record(n, rewards=rewards, shaped_rewards=rewards, actions=actions,
                 features={"tilted": tilted})  # fmt: skip
    [drought] = detect_reward_drought(rec, "t")
    ev = drought.evidence[0]
    assert "UP took 100% of them" in drought.summary and "tilted on 94%" in drought.summary
    assert ev.metrics["top_action_share"] == 1.0 and ev.metrics["tilted_share"] == 0.943
    [collapse] = detect_action_collapse(rec, "t")
    assert "UP takes" in collapse.summary and "tilted on 80%" in collapse.summary
    assert collapse.evidence[0].metrics["tilted_share"] == 0.8
    # Without a tilt feature the findings say nothing about tilting.
    [plain] = detect_reward_drought(record(n, rewards=rewards, shaped_rewards=rewards))
    assert "tilted" not in plain.summary and "tilted_share" not in plain.evidence[0].metrics


def test_a_long_drought_fires_in_a_long_episode_too() -> None:
    # A ball cradled on a held flipper: 1,200 dry steps with one action held at the end of a
    # game of 6,000 (a fifth of it, under drought_fraction): long enough in itself.
    n, start = 6000, 4800
    rewards = np.where(np.arange(n) % 10 == 0, 10.0, 0.0)
    rewards[start:] = 0.0
    actions = np.zeros(n, dtype=np.int64)
    actions[start:] = NAMES.index("UP")  # the flipper button held
    rec = record(n, rewards=rewards, shaped_rewards=rewards, actions=actions)
    [f] = detect_reward_drought(rec, "c")
    assert (f.evidence[0].step_start, f.evidence[0].step_end) == (start - 9, n - 1)
    assert "UP took 99%" in f.summary and f.severity == "warning"
    rewards[start + 200 :: 100] = 10.0  # dry stretches of 99-209 steps: nothing to report
    assert detect_reward_drought(record(n, rewards=rewards, shaped_rewards=rewards)) == []


def test_reward_drought_critical_without_any_reward() -> None:
    zero = np.zeros(300)
    [f] = detect_reward_drought(record(300, rewards=zero, shaped_rewards=zero))
    assert f.severity == "critical" and f.evidence[0].metrics["drought_fraction"] == 1.0


def test_reward_drought_quiet_with_regular_rewards() -> None:
    assert detect_reward_drought(record()) == []
    ones = np.ones(500)  # CartPole: +1 every step
    assert detect_reward_drought(record(rewards=ones, shaped_rewards=ones)) == []


# --------------------------------------------------------------------------- loops


def test_loops_fire_on_a_repeating_hash_cycle() -> None:
    hashes = np.arange(1, 501, dtype=np.uint64)
    hashes[200:320] = np.tile(np.array([7, 8, 9], dtype=np.uint64), 40)  # period 3, 120 steps
    [f] = detect_loops(record(obs_hash=hashes), "l")
    assert f.kind == "loop"
    [ev] = f.evidence  # periods 6, 9, ... are the same loop, not more evidence
    assert ev.metrics["period"] == 3 and (ev.step_start, ev.step_end) == (200, 319)
    assert f.severity == "warning"  # 24% of the episode


def test_loops_critical_when_stuck_on_one_observation() -> None:
    hashes = np.arange(1, 501, dtype=np.uint64)
    hashes[100:400] = 42
    [f] = detect_loops(record(obs_hash=hashes))
    assert f.severity == "critical" and f.evidence[0].metrics["period"] == 1
    assert f.evidence[0].metrics["loop_steps"] == 300


def test_loops_quiet_on_unique_or_unrecorded_hashes() -> None:
    assert detect_loops(record()) == []
    assert detect_loops(record(obs_hash=np.zeros(500, dtype=np.uint64))) == []
    short = np.arange(1, 501, dtype=np.uint64)
    short[10:20] = 5  # a 10-step pause is below loop_min_steps
    assert detect_loops(record(obs_hash=short)) == []


# --------------------------------------------------------------------------- Q over-estimation


def test_q_overestimation_fires_when_q_far_exceeds_the_realised_return() -> None:
    rewards = np.ones(300)
    g = discounted_returns(rewards, 0.99)
    [f] = detect_q_overestimation(
        record(300, rewards=rewards, shaped_rewards=rewards, q_taken=3 * g)
    )
    ev = f.evidence[0]
    assert f.severity == "critical" and ev.metrics["ratio"] == pytest.approx(3.0, rel=1e-3)
    assert ev.metrics["mean_gap"] == pytest.approx(2 * g.mean(), rel=1e-3)


def test_q_overestimation_uses_shaped_reward_and_skips_missing_q() -> None:
    raw, shaped = np.zeros(300), np.full(300, 2.0)
    g_shaped = discounted_returns(shaped, 0.99)
    # Q matches the shaped return it was trained on: no finding, although raw return is 0
    assert (
        detect_q_overestimation(record(300, rewards=raw, shaped_rewards=shaped, q_taken=g_shaped))
        == []
    )
    assert detect_q_overestimation(record(300, q_taken=np.full(300, np.nan))) == []


def test_q_overestimation_leaves_out_the_unknown_tail_of_a_truncated_episode() -> None:
    rewards = np.ones(400)
    q = np.full(400, 100.0)  # the true value of +1 forever at gamma 0.99
    th = Thresholds(q_over_rel=0.1)  # strict, so the tail's missing return would trip it
    full = record(400, rewards=rewards, shaped_rewards=rewards, q_taken=q)
    assert detect_q_overestimation(full, th=th) != []  # read as terminated: Q looks too high
    cut = record(400, rewards=rewards, shaped_rewards=rewards, q_taken=q, truncated=True)
    assert detect_q_overestimation(cut, th=th) == []


# --------------------------------------------------------------------------- planner fallbacks


def _call(outcome: str = "ok", reason: str | None = None, step: int = 0) -> PlannerCall:
    return PlannerCall(
        capability="strategy",
        backend="llm",
        outcome=outcome,
        fallback_reason=reason,
        requested_at_step=step,
        latency_ms=20.0,
    )


def test_planner_fallbacks_fire_with_reasons_and_timeouts() -> None:
    calls = [_call(step=0), _call("fallback", "timeout", 100), _call("fallback", "timeout", 200)]
    calls.append(_call("fallback", "invalid: epsilon > 1", 300))
    [f] = detect_planner_fallbacks(record(calls=calls), "p")
    ev = f.evidence[0]
    assert f.severity == "critical"  # 3 of 4
    assert ev.metrics["fallbacks"] == 3 and ev.metrics["timeouts"] == 2
    assert (ev.step_start, ev.step_end) == (100, 300)
    assert "timeout x2" in f.summary and "invalid x1" in f.summary


def test_planner_fallbacks_quiet_when_calls_succeed() -> None:
    assert detect_planner_fallbacks(record(calls=[_call(), _call("repaired")])) == []


# --------------------------------------------------------------------------- strategy effect


def _change(step: int, **strategy: object) -> StrategyChange:
    return StrategyChange(
        step=step,
        strategy=Strategy(horizon=200, **strategy),
        source="rules",
        requested_at_step=step,
        latency_ms=1.0,
    )


def test_strategy_no_effect_fires_when_actions_ignore_the_strategy() -> None:
    changes = [_change(100, allowed_actions=["FIRE"]), _change(300, action_bias={"UP": 1.0})]
    cycling = np.arange(500) % 4  # every action a quarter of the time, before and after
    [f] = detect_strategy_no_effect(record(actions=cycling, strategies=changes), "s")
    assert f.kind == "strategy_no_effect" and len(f.evidence) == 2
    ev = f.evidence[0]
    assert (ev.step_start, ev.step_end) == (100, 199)  # effect_window caps the window
    assert ev.metrics["shift"] == 0.0 and "FIRE" in ev.note


def test_strategy_no_effect_quiet_when_the_strategy_shows() -> None:
    actions = np.random.default_rng(0).integers(0, 4, 500)
    actions[100:300] = 1  # FIRE, as the strategy asks
    changes = [_change(100, allowed_actions=["FIRE"]), _change(300)]  # second: no directive
    assert detect_strategy_no_effect(record(actions=actions, strategies=changes)) == []
    # a strategy asking for what the executor does anyway is not a failure
    fire = np.ones(500, dtype=int)
    assert detect_strategy_no_effect(record(actions=fire, strategies=changes)) == []


def test_strategy_at_episode_start_is_judged_against_the_uniform_share() -> None:
    changes = [_change(0, action_bias={"NOOP": -1.0, "DOWN": -1.0})]  # favours FIRE and UP
    [f] = detect_strategy_no_effect(record(strategies=changes))  # random actions: ~50% anyway
    assert f.evidence[0].metrics["share_before"] == 0.5


# --------------------------------------------------------------------------- baseline and merge


def test_below_baseline_significance() -> None:
    [f] = detect_below_baseline([1.0, 2.0, 3.0], [10.0, 11.0, 12.0])
    assert f.severity == "warning" and "significant" in f.summary
    assert f.evidence[0].metrics["gap"] == -9.0
    [noisy] = detect_below_baseline([1.0, 30.0], [2.0, 31.0])
    assert noisy.severity == "info" and "not significant" in noisy.summary
    assert detect_below_baseline([10.0, 12.0], [1.0, 2.0]) == []


def test_run_detectors_merges_episodes_and_orders_by_severity() -> None:
    collapsed = record(actions=np.ones(500, dtype=int))
    recs = [record(seed=1), collapsed, record(seed=2, actions=np.ones(500, dtype=int))]
    findings = run_detectors(recs, ["a", "b", "c"], baseline_returns=[1e6, 2e6])
    kinds = [f.kind for f in findings]
    assert kinds == ["action_collapse", "below_baseline"]
    collapse = findings[0]
    assert [e.episode_id for e in collapse.evidence] == ["b", "c"]
    assert collapse.summary.endswith("(in 2 of 3 episodes)")
    with pytest.raises(ValueError, match="episode_ids"):
        run_detectors(recs, ["a"])


def test_digest_summarises_episodes() -> None:
    feats = {"ball_y": np.linspace(0.0, 100.0, 500)}
    recs = [record(features=feats), record(seed=3, features=feats)]
    base = [record(seed=4, rewards=np.full(500, 100.0))]
    d = digest(recs, episode_ids=["x", "y"], baseline=base)
    assert d.episodes == 2 and d.total_steps == 1000 and d.lengths == [500, 500]
    assert d.raw_returns == [500.0, 500.0] and d.baseline_mean_return == 50_000.0
    assert sum(d.action_histogram.values()) == 1000 and list(d.action_histogram) == NAMES
    assert d.features["ball_y"].min == 0.0 and d.features["ball_y"].max == 100.0
    assert [f.kind for f in d.findings] == ["below_baseline"]
    with pytest.raises(ValueError, match="different environments"):
        digest([record(), record(env_id="CartPole-v1")])
    with pytest.raises(ValueError, match="baseline"):
        digest([record()], baseline=[record(env_id="CartPole-v1")])
