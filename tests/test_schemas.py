"""The planner contracts: bounds, extra-forbid and validators of every answer model, the JSON
Schema export and its hash, and the strict wire schemas sent for structured output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from hybrid_agent.contracts import (
    MAX_REWARD_WEIGHT,
    AdvanceRule,
    Analysis,
    Curriculum,
    CurriculumStage,
    EpisodeDigest,
    Evidence,
    Finding,
    PlannerCall,
    PlanningContext,
    RewardSpec,
    RewardTerm,
    Strategy,
    Suggestion,
    answer_schema,
    schema_hash,
)
from hybrid_agent.planner.wire import WireError, from_wire, to_wire, wire_schema

ANSWERS: list[type[BaseModel]] = [Strategy, RewardSpec, Curriculum, Analysis]
ROOT = Path(__file__).resolve().parents[1]


def locs(err: ValidationError) -> set[str]:
    return {".".join(str(p) for p in e["loc"]) for e in err.errors()}


def rejected(model: type[BaseModel], data: dict[str, Any]) -> set[str]:
    """The fields pydantic names when it rejects ``data``."""
    with pytest.raises(ValidationError) as info:
        model.model_validate(data)
    return locs(info.value)


# --------------------------------------------------------------------------- Strategy


def test_strategy_defaults_mean_no_change() -> None:
    s = Strategy()
    assert (s.skill, s.action_bias, s.allowed_actions, s.epsilon) == (None, {}, None, None)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"action_bias": {"UP": 1.01}}, "action_bias.UP"),
        ({"action_bias": {"UP": -1.5}}, "action_bias.UP"),
        ({"action_bias": {f"A{i}": 0.1 for i in range(33)}}, "action_bias"),
        ({"epsilon": 1.2}, "epsilon"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"horizon": 0}, "horizon"),
        ({"horizon": 100_001}, "horizon"),
        ({"allowed_actions": []}, "allowed_actions"),
        ({"allowed_actions": ["UP FIRE"]}, "allowed_actions.0"),
        ({"skill": "a" * 49}, "skill"),
        ({"skill": "os.system('x')"}, "skill"),
        ({"rationale": "x" * 281}, "rationale"),
        ({"code": "print(1)"}, "code"),
    ],
)
def test_strategy_bounds(data: dict[str, Any], field: str) -> None:
    assert field in rejected(Strategy, data)


def test_strategy_is_frozen_and_names_unknown_actions() -> None:
    s = Strategy(action_bias={"UP": 0.5, "JUMP": 1.0}, allowed_actions=["UP", "FLY"], skill="x")
    with pytest.raises(ValidationError):
        s.epsilon = 0.5  # type: ignore[misc]
    assert s.problems(["UP", "DOWN"], ["survive"]) == [
        "action_bias: unknown action 'JUMP'",
        "allowed_actions: unknown action 'FLY'",
        "skill: unknown skill 'x'",
    ]
    assert Strategy(skill="survive", action_bias={"UP": 1}).problems(["UP"], ["survive"]) == []


# --------------------------------------------------------------------------- reward shaping


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"signal": "shell", "weight": 1}, "signal"),
        ({"signal": "step", "weight": MAX_REWARD_WEIGHT + 1}, "weight"),
        ({"signal": "step", "weight": -MAX_REWARD_WEIGHT - 1}, "weight"),
        ({"signal": "step", "weight": "heavy"}, "weight"),
        ({"signal": "step", "weight": 1, "scale": 2}, "scale"),
    ],
)
def test_reward_term_bounds(data: dict[str, Any], field: str) -> None:
    assert field in rejected(RewardTerm, data)


@pytest.mark.parametrize(
    "data",
    [
        {"signal": "action", "weight": 1},  # action missing
        {"signal": "step", "weight": 1, "action": "UP"},  # action on a non-action term
        {"signal": "potential", "weight": 1},  # feature missing
        {"signal": "life_lost", "weight": 1, "feature": "ball_y"},
    ],
)
def test_reward_term_operands_match_the_signal(data: dict[str, Any]) -> None:
    with pytest.raises(ValidationError, match="required for signal"):
        RewardTerm.model_validate(data)


def test_reward_spec_bounds_and_problems() -> None:
    assert "clip" in rejected(RewardSpec, {"clip": 0})
    assert "gamma" in rejected(RewardSpec, {"gamma": 1.5})
    assert "terms" in rejected(RewardSpec, {"terms": [{"signal": "step", "weight": 0}] * 17})
    spec = RewardSpec(
        terms=[
            RewardTerm(signal="action", weight=1, action="JUMP"),
            RewardTerm(signal="potential", weight=1, feature="height"),
            RewardTerm(signal="potential", weight=1, feature="position"),
        ]
    )
    assert spec.problems(["LEFT", "RIGHT"], ["position"]) == [
        "terms[0].action: unknown action 'JUMP'",
        "terms[1].feature: unknown feature 'height'",
    ]


# --------------------------------------------------------------------------- curriculum


def test_advance_rule_holds_on_the_window_mean() -> None:
    rule = AdvanceRule(threshold=10.0, window=3)
    assert not rule.holds([100.0, 100.0])  # not enough measurements yet
    assert rule.holds([0.0, 9.0, 10.0, 11.0])  # mean of the last 3 is 10
    assert not rule.holds([100.0, 9.0, 9.0, 11.0])  # older values don't count
    at_most = AdvanceRule(metric="eval_mean_length", op="<=", threshold=50.0, window=1)
    assert at_most.holds([40.0]) and not at_most.holds([60.0])
    assert "window" in rejected(AdvanceRule, {"threshold": 0, "window": 0})
    assert "metric" in rejected(AdvanceRule, {"threshold": 0, "metric": "loss"})


def test_curriculum_bounds_and_unique_names() -> None:
    assert "stages" in rejected(Curriculum, {"stages": []})
    stage = {"name": "a", "budget_steps": 100}
    assert "stages.0.budget_steps" in rejected(
        Curriculum, {"stages": [{**stage, "budget_steps": 99}]}
    )
    assert "stages.0.epsilon" in rejected(Curriculum, {"stages": [{**stage, "epsilon": 2}]})
    assert "stages" in rejected(Curriculum, {"stages": [stage] * 13})
    with pytest.raises(ValidationError, match="unique"):
        Curriculum.model_validate({"stages": [stage, stage]})
    ok = Curriculum.model_validate({"stages": [stage, {**stage, "name": "b"}]})
    assert [s.name for s in ok.stages] == ["a", "b"]


# --------------------------------------------------------------------------- analysis


def test_suggestion_carries_exactly_the_payload_of_its_target() -> None:
    with pytest.raises(ValidationError, match="exactly the field 'reward_spec'"):
        Suggestion(target="reward_spec", rationale="r", hyperparameters={"lr": 1e-4})
    with pytest.raises(ValidationError, match="exactly the field 'strategy'"):
        Suggestion(target="strategy", rationale="r", strategy=Strategy(), reward_spec=RewardSpec())
    ok = Suggestion(target="hyperparameters", rationale="r", hyperparameters={"double_dqn": True})
    assert ok.hyperparameters == {"double_dqn": True}


def test_analysis_bounds() -> None:
    assert "narrative" in rejected(Analysis, {"narrative": "x" * 4001})
    assert "findings.0.kind" in rejected(Analysis, {"findings": [{"kind": "bug", "summary": ""}]})
    assert "findings.0.severity" in rejected(
        Analysis, {"findings": [{"kind": "loop", "summary": "", "severity": "fatal"}]}
    )
    assert "step_start" in rejected(Evidence, {"step_start": -1})
    assert "suggestions" in rejected(
        Analysis,
        {"suggestions": [{"target": "strategy", "rationale": "", "strategy": {}}] * 11},
    )


def test_inputs_forbid_extra_fields_and_bound_their_lists() -> None:
    base = {"env_id": "CartPole-v1", "action_names": ["LEFT", "RIGHT"]}
    assert "extra" in rejected(PlanningContext, {**base, "extra": 1})
    assert "recent_rewards" in rejected(PlanningContext, {**base, "recent_rewards": [0.0] * 257})
    assert "event" in rejected(PlanningContext, {**base, "event": "whenever"})
    digest = EpisodeDigest(**base, raw_returns=[1.0, 3.0])
    assert digest.mean_raw_return == 2.0
    assert EpisodeDigest(**base).mean_raw_return is None


def test_planner_call_bounds() -> None:
    assert "fallback_reason" in rejected(
        PlannerCall, {"capability": "strategy", "backend": "llm", "fallback_reason": "x" * 501}
    )
    assert "backend" in rejected(PlannerCall, {"capability": "strategy", "backend": "oracle"})


# --------------------------------------------------------------------------- JSON Schema


@pytest.mark.parametrize("model", ANSWERS, ids=lambda m: m.__name__)
def test_answer_schema_export_forbids_extra_fields(model: type[BaseModel]) -> None:
    schema = answer_schema(model)
    objects = [schema, *schema.get("$defs", {}).values()]
    assert all(o.get("additionalProperties") is False for o in objects if "properties" in o)
    json.dumps(schema)  # plain JSON


def test_schema_hash_is_stable_and_distinct() -> None:
    hashes = {m.__name__: schema_hash(m) for m in ANSWERS}
    assert len(set(hashes.values())) == len(ANSWERS)
    assert all(len(h) == 16 and int(h, 16) >= 0 for h in hashes.values())
    assert hashes == {m.__name__: schema_hash(m) for m in ANSWERS}
    # Same value in a fresh interpreter with another hash seed: nothing depends on set order.
    code = (
        "import json; from hybrid_agent.contracts import *; "
        "print(json.dumps({m.__name__: schema_hash(m) for m in "
        "[Strategy, RewardSpec, Curriculum, Analysis]}))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert json.loads(out.stdout) == hashes


# --------------------------------------------------------------------------- strict wire schemas


def _nodes(node: Any) -> list[dict[str, Any]]:
    if isinstance(node, dict):
        return [node, *(n for v in node.values() for n in _nodes(v))]
    if isinstance(node, list):
        return [n for v in node for n in _nodes(v)]
    return []


@pytest.mark.parametrize("model", ANSWERS, ids=lambda m: m.__name__)
def test_wire_schema_fits_openai_strict_mode(model: type[BaseModel]) -> None:
    schema = wire_schema(model)
    for node in _nodes(schema):
        if node.get("type") == "object":
            assert node["additionalProperties"] is False
            assert node["required"] == list(node["properties"])
        for banned in ("$ref", "$defs", "default", "patternProperties", "propertyNames"):
            assert banned not in node
        assert "maxLength" not in node and "maxProperties" not in node
    assert wire_schema(model) == schema and wire_schema(model) is not schema


def test_wire_schema_keeps_the_bounds() -> None:
    props = wire_schema(Strategy)["properties"]
    epsilon = props["epsilon"]["anyOf"][0]
    assert (epsilon["minimum"], epsilon["maximum"]) == (0.0, 1.0)
    bias = props["action_bias"]["anyOf"][0]
    assert bias["type"] == "array" and bias["maxItems"] == 32
    assert bias["items"]["properties"]["value"] == {"type": "number", "minimum": -1, "maximum": 1}
    assert "At most 280 characters" in props["rationale"]["description"]


ROUND_TRIP: list[BaseModel] = [
    Strategy(action_bias={"UP": 0.5, "LEFT": -1.0}, allowed_actions=["UP", "LEFT"], epsilon=0.0),
    RewardSpec(terms=[RewardTerm(signal="potential", weight=2.0, feature="x")], clip=1.0),
    Curriculum(
        stages=[
            CurriculumStage(
                name="a",
                env_overrides={"max_episode_steps": 200, "repeat_action_probability": 0.0},
                budget_steps=500,
                advance=AdvanceRule(threshold=1.0),
            ),
            CurriculumStage(name="b", reward=RewardSpec(), budget_steps=500),
        ]
    ),
    Analysis(
        findings=[Finding(kind="loop", summary="s", evidence=[Evidence(metrics={"p": 8.0})])],
        suggestions=[
            Suggestion(target="hyperparameters", hyperparameters={"lr": 1e-4}, rationale="r"),
            Suggestion(target="strategy", strategy=Strategy(action_bias={"A": 1}), rationale="r"),
        ],
    ),
]


@pytest.mark.parametrize("answer", ROUND_TRIP, ids=lambda a: type(a).__name__)
def test_wire_round_trip(answer: BaseModel) -> None:
    wired = to_wire(answer)
    assert type(answer).model_validate(from_wire(json.loads(json.dumps(wired)), type(answer))) == (
        answer
    )


def test_from_wire_maps_null_to_defaults_and_pairs_to_maps() -> None:
    data = {
        "skill": None,
        "action_bias": [{"key": "UP", "value": 0.25}],
        "allowed_actions": None,
        "epsilon": None,
        "horizon": None,
        "rationale": None,
    }
    s = Strategy.model_validate(from_wire(data, Strategy))
    assert s == Strategy(action_bias={"UP": 0.25})


def test_from_wire_rejects_ambiguous_pairs() -> None:
    with pytest.raises(WireError, match="not a new string key"):
        from_wire(
            {"action_bias": [{"key": "UP", "value": 1}, {"key": "UP", "value": -1}]}, Strategy
        )
    with pytest.raises(WireError, match="exactly 'key' and 'value'"):
        from_wire({"action_bias": [{"name": "UP", "value": 1}]}, Strategy)
