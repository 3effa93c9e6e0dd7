"""The planner's contracts: what it answers (data, never code) and what it is given.

Every answer model is bounded: numbers have ranges, strings have lengths, lists have sizes, and
unknown fields are rejected (``extra="forbid"``). A reply from any backend is parsed into one of
these models or discarded. These models are shared by the executor, the reward-shaping wrapper,
the agent loop, the store, the service and the training jobs.
"""

from __future__ import annotations

import functools
import hashlib
import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

# Names the planner may use: ALE action meanings ("UPFIRE"), describer features ("ball_y"),
# skills ("survive"). Identifier-like and short, so no free text slips in through a name.
Name = Annotated[str, StringConstraints(min_length=1, max_length=48, pattern=r"^[A-Za-z0-9_.-]+$")]
ShortText = Annotated[str, StringConstraints(max_length=500)]

MAX_REWARD_WEIGHT = 1000.0


class _Answer(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# --------------------------------------------------------------------------- strategy


ActionBias = dict[Name, Annotated[float, Field(ge=-1.0, le=1.0)]]
Comparison = Literal["<", "<=", ">", ">=", "==", "!="]
MAX_RULES = 8
MAX_CONDITIONS = 4
FEATURE_VALUE_BOUND = 1e9


class Condition(_Answer):
    """``feature op value``, e.g. ``ball_y >= 160``; false when the feature is not reported."""

    feature: Name = Field(description="A describer feature of this environment.")
    op: Comparison
    value: float = Field(ge=-FEATURE_VALUE_BOUND, le=FEATURE_VALUE_BOUND)


class StrategyRule(_Answer):
    """While every condition holds, its fields replace the strategy's own (null = keep them)."""

    when: list[Condition] = Field(min_length=1, max_length=MAX_CONDITIONS)
    action_bias: ActionBias | None = Field(
        None, max_length=32, description="Replaces the strategy's action_bias; null = keep it."
    )
    allowed_actions: list[Name] | None = Field(
        None, min_length=1, max_length=32, description="Replaces allowed_actions; null = keep."
    )
    epsilon: float | None = Field(
        None, ge=0.0, le=1.0, description="Replaces epsilon; null = keep."
    )
    rationale: str = Field("", max_length=120)


class Strategy(_Answer):
    """Direction for the executor over the next ``horizon`` steps.

    Each step the executor scores action ``a`` as

        q'[a] = q[a] + beta * bias[a] * (max(q) - min(q) + 1e-6 * (1 + |max(q)|))

    (``beta`` = 1 unless the executor is built otherwise), so a bias of +1 lifts an action
    above every unbiased one whatever the scale of Q, and a small bias only breaks near-ties;
    then masks to ``allowed_actions`` (q' = -inf elsewhere) and acts epsilon-greedily with
    ``epsilon`` when given (random actions drawn only among the allowed ones).

    ``rules`` make the direction conditional at step rate: every step, the first rule all of
    whose conditions hold on the describer's features supplies ``action_bias``,
    ``allowed_actions`` and ``epsilon`` (each of its null fields keeps the strategy's own);
    when no rule holds, the strategy's own fields apply.
    """

    skill: Name | None = Field(None, description="Executor model to act; null = the default.")
    action_bias: ActionBias = Field(
        default_factory=dict,
        max_length=32,
        description="Action name -> bias in [-1, 1], in units of this step's Q range "
        "(max q - min q): +1 makes the action at least tie the best one.",
    )
    allowed_actions: list[Name] | None = Field(
        None, min_length=1, max_length=32, description="Only these actions may be taken."
    )
    epsilon: float | None = Field(None, ge=0.0, le=1.0, description="Exploration override.")
    rules: list[StrategyRule] = Field(
        default_factory=list,
        max_length=MAX_RULES,
        description="Conditional overrides checked every step in order; the first whose "
        "conditions all hold applies.",
    )
    horizon: int = Field(100, ge=1, le=100_000, description="Steps this strategy is meant for.")
    rationale: str = Field("", max_length=280, description="Why, in one or two sentences.")

    def problems(
        self,
        action_names: list[str],
        skills: list[str] | None = None,
        features: list[str] | None = None,
    ) -> list[str]:
        """Names this strategy uses that the environment or the skill registry doesn't know.

        ``features`` None = the caller cannot tell which features exist: rule features are not
        checked (the executor treats an unreported feature as a false condition).
        """
        known = set(action_names)
        out = _action_problems("", self.action_bias, self.allowed_actions, known)
        for i, rule in enumerate(self.rules):
            where = f"rules[{i}]."
            out += _action_problems(where, rule.action_bias or {}, rule.allowed_actions, known)
            if features is not None:
                out += [
                    f"{where}when[{j}].feature: unknown feature {c.feature!r}"
                    for j, c in enumerate(rule.when)
                    if c.feature not in features
                ]
        if self.skill is not None and self.skill not in (skills or []):
            out.append(f"skill: unknown skill {self.skill!r}")
        return out


def _action_problems(
    where: str, bias: dict[str, float], allowed: list[str] | None, known: set[str]
) -> list[str]:
    out = [f"{where}action_bias: unknown action {a!r}" for a in bias if a not in known]
    out += [
        f"{where}allowed_actions: unknown action {a!r}" for a in allowed or [] if a not in known
    ]
    return out


# --------------------------------------------------------------------------- reward shaping

RewardSignal = Literal["env_reward", "life_lost", "step", "action", "terminal", "potential"]


class RewardTerm(_Answer):
    """One whitelisted reward signal with a bounded weight.

    - ``env_reward``: scales the game's reward (weights of several such terms add up; without
      any ``env_reward`` term the game's reward is kept at scale 1).
    - ``life_lost``: added on each step where a life is lost.
    - ``step``: added on every step (negative = hurry, positive = survive).
    - ``action``: added whenever ``action`` is taken.
    - ``terminal``: added when the episode terminates (not on truncation).
    - ``potential``: ``weight * (gamma * phi(s') - phi(s))`` with ``phi`` the describer
      ``feature``; policy-invariant shaping.
    """

    signal: RewardSignal
    weight: float = Field(ge=-MAX_REWARD_WEIGHT, le=MAX_REWARD_WEIGHT)
    action: Name | None = Field(None, description="Action name, for signal == 'action'.")
    feature: Name | None = Field(None, description="Describer feature, for signal == 'potential'.")

    @model_validator(mode="after")
    def _operands(self) -> RewardTerm:
        if (self.signal == "action") != (self.action is not None):
            raise ValueError("`action` is required for signal 'action' and only for it")
        if (self.signal == "potential") != (self.feature is not None):
            raise ValueError("`feature` is required for signal 'potential' and only for it")
        return self


class RewardSpec(_Answer):
    """A reward-shaping recipe: a sum of whitelisted terms, optionally clipped."""

    terms: list[RewardTerm] = Field(default_factory=list, max_length=16)
    clip: float | None = Field(
        None, gt=0, le=MAX_REWARD_WEIGHT, description="Clip the shaped reward to [-clip, clip]."
    )
    gamma: float = Field(0.99, ge=0.0, le=1.0, description="Discount of the potential terms.")
    rationale: str = Field("", max_length=280)

    def problems(self, action_names: list[str], features: list[str]) -> list[str]:
        """Action or feature names that this environment doesn't have."""
        out = []
        for i, t in enumerate(self.terms):
            if t.action is not None and t.action not in action_names:
                out.append(f"terms[{i}].action: unknown action {t.action!r}")
            if t.feature is not None and t.feature not in features:
                out.append(f"terms[{i}].feature: unknown feature {t.feature!r}")
        return out


# --------------------------------------------------------------------------- curriculum

CurriculumMetric = Literal[
    "eval_mean_return", "train_mean_return", "eval_mean_length", "train_mean_length"
]
OverrideValue = bool | int | float | str


class AdvanceRule(_Answer):
    """Advance when ``metric`` averaged over the last ``window`` measurements passes."""

    metric: CurriculumMetric = "eval_mean_return"
    op: Literal[">=", "<="] = ">="
    threshold: float = Field(ge=-1e9, le=1e9)
    window: int = Field(3, ge=1, le=100)

    def holds(self, values: list[float]) -> bool:
        if len(values) < self.window:
            return False
        mean = sum(values[-self.window :]) / self.window
        return mean >= self.threshold if self.op == ">=" else mean <= self.threshold


class CurriculumStage(_Answer):
    """One stage: env overrides (from the family's whitelist), reward, exploration, budget."""

    name: Name
    env_overrides: dict[Name, OverrideValue] = Field(default_factory=dict, max_length=16)
    reward: RewardSpec | None = None
    epsilon: float | None = Field(
        None, ge=0.0, le=1.0, description="Exploration floor for this stage; null = schedule."
    )
    budget_steps: int = Field(ge=100, le=50_000_000)
    advance: AdvanceRule | None = Field(None, description="Null = run the whole budget.")


class Curriculum(_Answer):
    """Ordered stages a training job runs through."""

    stages: list[CurriculumStage] = Field(min_length=1, max_length=12)
    rationale: str = Field("", max_length=500)

    @model_validator(mode="after")
    def _unique_names(self) -> Curriculum:
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError("stage names must be unique")
        return self


# --------------------------------------------------------------------------- analysis

FindingKind = Literal[
    "action_collapse",
    "early_death",
    "reward_drought",
    "loop",
    "q_overestimation",
    "planner_fallback",
    "strategy_no_effect",
    "below_baseline",
    "other",
]
Severity = Literal["info", "warning", "critical"]


class Evidence(_Answer):
    step_start: int | None = Field(None, ge=0)
    step_end: int | None = Field(None, ge=0)
    episode_id: str | None = Field(None, max_length=64)
    metrics: dict[Name, float] = Field(default_factory=dict, max_length=32)
    note: ShortText = ""


class Finding(_Answer):
    kind: FindingKind
    severity: Severity = "warning"
    summary: str = Field(max_length=300)
    evidence: list[Evidence] = Field(default_factory=list, max_length=20)


SuggestionTarget = Literal["reward_spec", "hyperparameters", "curriculum", "strategy"]


class Suggestion(_Answer):
    """A structured change a training job accepts as is; exactly the field for ``target``."""

    target: SuggestionTarget
    rationale: str = Field(max_length=500)
    reward_spec: RewardSpec | None = None
    hyperparameters: dict[Name, bool | int | float] | None = Field(None, max_length=16)
    curriculum: Curriculum | None = None
    strategy: Strategy | None = None

    @model_validator(mode="after")
    def _one_payload(self) -> Suggestion:
        payloads = {
            "reward_spec": self.reward_spec,
            "hyperparameters": self.hyperparameters,
            "curriculum": self.curriculum,
            "strategy": self.strategy,
        }
        given = [k for k, v in payloads.items() if v is not None]
        if given != [self.target]:
            raise ValueError(f"target {self.target!r} needs exactly the field {self.target!r}")
        return self


class Analysis(_Answer):
    findings: list[Finding] = Field(default_factory=list, max_length=50)
    suggestions: list[Suggestion] = Field(default_factory=list, max_length=10)
    narrative: str = Field("", max_length=4000)


# --------------------------------------------------------------------------- inputs

EnvFamily = Literal["atari", "classic_control"]
PlanningEvent = Literal["episode_start", "periodic", "life_lost"]


class _Input(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class PlanningContext(_Input):
    """What the planner sees when asked for a strategy."""

    env_id: str
    event: PlanningEvent = "periodic"
    step: int = Field(0, ge=0, description="Step of the episode at which the request was made.")
    features: dict[str, float] = Field(default_factory=dict)
    feature_ranges: dict[str, tuple[float, float]] = Field(
        default_factory=dict, description="(low, high) of features whose range is known."
    )
    lives: int | None = None
    recent_rewards: list[float] = Field(default_factory=list, max_length=256)
    recent_actions: dict[str, int] = Field(default_factory=dict, description="Action histogram.")
    action_names: list[str]
    skills: list[str] = Field(default_factory=list)
    current: Strategy | None = None


class TaskInfo(_Input):
    """What the planner sees when asked for reward shaping or a curriculum."""

    env_id: str
    family: EnvFamily
    action_names: list[str]
    features: list[str] = Field(default_factory=list, description="Describer feature names.")
    has_lives: bool = False
    total_steps: int | None = Field(None, ge=1)
    env_overrides: list[str] = Field(
        default_factory=list, description="Env override names a curriculum may use."
    )
    description: str = Field("", max_length=2000)


class FeatureStats(_Input):
    mean: float
    min: float
    max: float


class EpisodeDigest(_Input):
    """A compact summary of one or more episodes, for failure analysis."""

    env_id: str
    episode_ids: list[str] = Field(default_factory=list)
    episodes: int = Field(1, ge=1)
    total_steps: int = Field(0, ge=0)
    raw_returns: list[float] = Field(default_factory=list)
    lengths: list[int] = Field(default_factory=list)
    lives_lost: int = 0
    action_names: list[str]
    action_histogram: dict[str, int] = Field(default_factory=dict)
    features: dict[str, FeatureStats] = Field(default_factory=dict)
    recent_rewards: list[float] = Field(default_factory=list, max_length=256)
    skills: list[str] = Field(default_factory=list)
    planner_fallbacks: int = 0
    baseline_mean_return: float | None = None
    findings: list[Finding] = Field(
        default_factory=list, description="What the detectors measured; the planner narrates."
    )

    @property
    def mean_raw_return(self) -> float | None:
        return sum(self.raw_returns) / len(self.raw_returns) if self.raw_returns else None


# --------------------------------------------------------------------------- JSON Schema


def answer_schema(model: type[BaseModel]) -> dict[str, Any]:
    """JSON Schema of an answer model, as sent for structured output."""
    return model.model_json_schema()


@functools.cache
def schema_hash(model: type[BaseModel]) -> str:
    """Stable short hash of an answer model's schema (recorded with every planner call).

    Cached: building a pydantic JSON schema costs milliseconds and the models never change.
    """
    blob = json.dumps(answer_schema(model), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
