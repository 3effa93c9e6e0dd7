"""The rules planner: deterministic answers per family and game, valid for the env they're for."""

from __future__ import annotations

import pytest

from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import (
    DEFAULT_TOTAL_STEPS,
    EpisodeDigest,
    Evidence,
    FeatureStats,
    Finding,
    Planner,
    PlanningContext,
    TaskInfo,
)
from hybrid_agent.envs import task_info
from hybrid_agent.executor.config import DQNConfig
from hybrid_agent.planner import (
    LLMPlanner,
    RulesPlanner,
    curriculum_problems,
    make_planner,
    reward_problems,
    strategy_problems,
)

PINBALL = "ALE/VideoPinball-v5"
PINBALL_ACTIONS = ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPFIRE", "RIGHTFIRE", "LEFTFIRE"]


@pytest.fixture(scope="module")
def planner() -> RulesPlanner:
    return RulesPlanner()


def pinball_ctx(event: str = "periodic", **features: float) -> PlanningContext:
    return PlanningContext.model_validate(
        {"env_id": PINBALL, "event": event, "features": features, "action_names": PINBALL_ACTIONS}
    )


# --------------------------------------------------------------------------- factory


def test_make_planner_picks_the_kind_from_settings_or_the_override(tmp_path) -> None:
    assert isinstance(make_planner(PlannerSettings()), RulesPlanner)
    llm = make_planner(PlannerSettings(), kind="llm", cache_dir=tmp_path)
    assert isinstance(llm, LLMPlanner) and llm.cache is not None
    assert llm.cache.directory == tmp_path
    assert isinstance(make_planner(PlannerSettings(kind="llm"), kind="rules"), RulesPlanner)
    for p in (make_planner(PlannerSettings()), llm):
        assert isinstance(p, Planner)


def test_make_planner_rejects_an_unknown_kind_by_name() -> None:
    with pytest.raises(ValueError, match="'oracle'"):
        make_planner(PlannerSettings(), kind="oracle")


def test_other_atari_presses_fire_only_on_a_new_ball(planner: RulesPlanner) -> None:
    names = ["NOOP", "FIRE", "RIGHT", "LEFT"]
    start = PlanningContext(env_id="ALE/Breakout-v5", event="life_lost", action_names=names)
    assert planner.strategy(start).value.action_bias == {"FIRE": 1.0}
    periodic = start.model_copy(update={"event": "periodic"})
    assert planner.strategy(periodic).value.action_bias == {}


# --------------------------------------------------------------------------- classic control


def test_cartpole(planner: RulesPlanner) -> None:
    task = task_info("CartPole-v1").model_copy(update={"total_steps": 50_000})
    ctx = PlanningContext(
        env_id="CartPole-v1", features={"pole_angle": 0.1}, action_names=task.action_names
    )
    s = planner.strategy(ctx).value
    assert s.action_bias == {} and s.allowed_actions is None and s.epsilon is None
    assert planner.reward_shaping(task).value.terms == []
    cur = planner.curriculum(task).value
    assert [s.env_overrides for s in cur.stages] == [
        {"max_episode_steps": 200},
        {"max_episode_steps": 500},
    ]
    first = cur.stages[0].advance
    assert first is not None and first.metric == "eval_mean_return" and first.threshold == 180
    assert sum(s.budget_steps for s in cur.stages) == 50_000
    assert curriculum_problems(cur, task) == []


def test_mountaincar(planner: RulesPlanner) -> None:
    task = task_info("MountainCar-v0").model_copy(update={"total_steps": 60_000})
    spec = planner.reward_shaping(task).value
    assert [(t.signal, t.feature) for t in spec.terms] == [("potential", "position")]
    assert spec.terms[0].weight > 0  # the flag is on the right: higher position, higher phi
    assert reward_problems(spec, task) == []

    cur = planner.curriculum(task).value
    assert [s.name for s in cur.stages] == ["shaped", "less_shaping", "raw"]
    weights = [sum(t.weight for t in (s.reward.terms if s.reward else [])) for s in cur.stages]
    assert weights[0] > weights[1] > weights[2] == 0  # shaping fades out; last stage is raw
    eps = [s.epsilon for s in cur.stages]
    assert eps[0] is not None and eps[1] is not None and eps[0] > eps[1] and eps[2] is None
    assert sum(s.budget_steps for s in cur.stages) == 60_000
    assert cur.stages[-1].advance is None
    assert curriculum_problems(cur, task) == []


def test_curriculum_uses_only_overrides_the_task_allows(planner: RulesPlanner) -> None:
    task = task_info("CartPole-v1").model_copy(update={"env_overrides": []})
    cur = planner.curriculum(task).value
    assert [s.name for s in cur.stages] == ["full"] and cur.stages[0].env_overrides == {}
    assert cur.stages[0].budget_steps == DEFAULT_TOTAL_STEPS["classic_control"]


def test_rules_answers_are_deterministic(planner: RulesPlanner) -> None:
    task = task_info("MountainCar-v0")
    assert planner.curriculum(task).value == planner.curriculum(task).value
    ctx = pinball_ctx(ball_x=30, ball_y=170)
    assert planner.strategy(ctx).value == RulesPlanner().strategy(ctx).value


@pytest.mark.parametrize("env_id", ["CartPole-v1", "MountainCar-v0", "Acrobot-v1", PINBALL])
def test_rules_answers_fit_the_real_env(planner: RulesPlanner, env_id: str) -> None:
    task = task_info(env_id)
    assert reward_problems(planner.reward_shaping(task).value, task) == []
    assert curriculum_problems(planner.curriculum(task).value, task) == []
    for event in ("episode_start", "periodic", "life_lost"):
        ctx = PlanningContext.model_validate(
            {"env_id": env_id, "event": event, "action_names": task.action_names}
        )
        assert strategy_problems(planner.strategy(ctx).value, ctx) == []


# --------------------------------------------------------------------------- analysis


def _finding(kind: str, severity: str = "warning") -> Finding:
    return Finding.model_validate(
        {"kind": kind, "severity": severity, "summary": f"{kind} measured", "evidence": [{}]}
    )


def test_analysis_turns_findings_into_structured_suggestions(planner: RulesPlanner) -> None:
    digest = EpisodeDigest(
        env_id="MountainCar-v0",
        episodes=3,
        total_steps=600,
        raw_returns=[-200.0, -200.0, -200.0],
        lengths=[200, 200, 200],
        action_names=["LEFT", "NOOP", "RIGHT"],
        features={
            "position": FeatureStats(mean=-0.5, min=-0.7, max=-0.3),
            "velocity": FeatureStats(mean=0.0, min=-0.01, max=0.01),
        },
        baseline_mean_return=-150.0,
        findings=[
            _finding("action_collapse", "critical"),
            _finding("reward_drought"),
            _finding("loop", "info"),
            _finding("q_overestimation"),
            _finding("below_baseline"),
        ],
    )
    planned = planner.analyze(digest)
    a = planned.value
    assert planned.call.capability == "analyze" and planned.call.backend == "rules"
    assert a.findings == digest.findings
    by_target = {(s.target, k) for s in a.suggestions for k in _payload_keys(s)}
    assert ("hyperparameters", "exploration_final_eps") in by_target  # collapse -> explore more
    assert ("reward_spec", "potential:position") in by_target  # drought -> potential shaping
    assert ("strategy", "epsilon") in by_target  # loop -> exploration while acting
    assert ("hyperparameters", "double_dqn") in by_target  # q_overestimation
    assert len(a.suggestions) == 4  # below_baseline is narrated, not turned into a change
    for f in digest.findings:
        assert f.summary in a.narrative
    for s in a.suggestions:  # hyperparameter suggestions are real, in-range DQNConfig changes
        if s.hyperparameters is not None:
            DQNConfig.model_validate(s.hyperparameters)
    assert a.narrative.index("[critical]") < a.narrative.index("[warning]")
    assert "below the baseline of -150.0" in a.narrative


def _payload_keys(s) -> list[str]:
    if s.hyperparameters is not None:
        return list(s.hyperparameters)
    if s.reward_spec is not None:
        return [f"{t.signal}:{t.feature}" if t.feature else t.signal for t in s.reward_spec.terms]
    if s.strategy is not None:
        return [k for k, v in s.strategy.model_dump().items() if v not in (None, {}, "", 100)]
    return ["curriculum"]


@pytest.mark.parametrize(("lives_lost", "signal"), [(3, "life_lost"), (0, "terminal")])
def test_early_death_suggests_a_penalty_for_dying(
    planner: RulesPlanner, lives_lost: int, signal: str
) -> None:
    digest = EpisodeDigest(
        env_id=PINBALL if lives_lost else "CartPole-v1",
        action_names=PINBALL_ACTIONS,
        lives_lost=lives_lost,
        findings=[_finding("early_death")],
    )
    (s,) = planner.analyze(digest).value.suggestions
    assert s.reward_spec is not None
    assert [t.signal for t in s.reward_spec.terms] == [signal]
    assert s.reward_spec.terms[0].weight < 0


def test_analysis_without_findings_says_so(planner: RulesPlanner) -> None:
    digest = EpisodeDigest(env_id="CartPole-v1", action_names=["LEFT", "RIGHT"], raw_returns=[500])
    a = planner.analyze(digest).value
    assert a.findings == [] and a.suggestions == []
    assert "No failure patterns" in a.narrative and "500.0" in a.narrative


def test_evidence_is_kept_with_each_finding(planner: RulesPlanner) -> None:
    finding = Finding(
        kind="loop",
        summary="same 8 steps repeated",
        evidence=[Evidence(step_start=10, step_end=90, metrics={"period": 8.0})],
    )
    digest = EpisodeDigest(env_id="CartPole-v1", action_names=["LEFT", "RIGHT"], findings=[finding])
    assert planner.analyze(digest).value.findings[0].evidence == finding.evidence


def test_task_info_is_all_the_rules_planner_needs(planner: RulesPlanner) -> None:
    """No env import needed: a hand-written TaskInfo gets the same answer as the real one."""
    real = task_info("MountainCar-v0")
    hand = TaskInfo(
        env_id="MountainCar-v0",
        family="classic_control",
        action_names=["LEFT", "NOOP", "RIGHT"],
        features=["position", "velocity"],
        env_overrides=["goal_velocity", "max_episode_steps"],
    )
    assert planner.curriculum(hand).value == planner.curriculum(real).value
