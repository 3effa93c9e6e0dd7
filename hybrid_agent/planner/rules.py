"""The offline planner: deterministic rules per environment family and per game.

It is the default backend and the fallback of every other one, so it never fails: each method
answers for any input, using only the action names and features the input carries (no import of
``hybrid_agent.envs``). Where a rule needs an action or feature the environment lacks, the rule
is skipped rather than answered with an unknown name.

Video Pinball facts used below were measured with ``ale.getRAM()`` on ``ALE/VideoPinball-v5``:

- Actions: ``NOOP FIRE UP RIGHT LEFT DOWN UPFIRE RIGHTFIRE LEFTFIRE``. ``LEFT`` raises the left
  flipper, ``RIGHT`` the right one, ``UP`` both.
- Launching needs ``DOWN`` (pull the plunger) followed by ``FIRE`` (release); ``FIRE`` alone
  leaves the ball resting at ``(ball_x, ball_y) == (149, 132)``, where it also waits after a lost
  life.
- ``ball_y`` grows downwards (screen coordinates, 27..194); a falling ball turns on a raised
  flipper around y = 180 (the describer's flipper line, which ``ball_eta`` counts down to) and
  drains past ~190; "low" is ``ball_y >= 160``. It falls 8-12 px per agent step there, which
  ``ball_eta`` (steps to that line) takes into account. The playfield's middle is at
  ``ball_x`` ~ 80.
- FIRE together with a direction (``UPFIRE``, ``RIGHTFIRE``, ``LEFTFIRE``) nudges the table:
  every frame of it fills the nudge meter (RAM byte 36, the describer's ``nudge_meter``), and a
  meter held full tilts the table (byte 43, ``tilted``): the flippers die and nothing scores
  until the ball drains. Held, any of the three scores 0 (measured: 9 of 9 games), so the
  strategy never allows them, and the reward shaping charges for each one.
"""

from __future__ import annotations

from collections.abc import Iterable

from hybrid_agent.contracts import (
    DEFAULT_TOTAL_STEPS,
    AdvanceRule,
    Analysis,
    Capability,
    Condition,
    Curriculum,
    CurriculumStage,
    EpisodeDigest,
    Lookahead,
    Planned,
    PlannerCall,
    PlanningContext,
    RewardSpec,
    RewardTerm,
    Stopwatch,
    Strategy,
    StrategyRule,
    Suggestion,
    TaskInfo,
)
from hybrid_agent.planner.checks import env_features

LIFE_LOST_PENALTY = -100.0  # the seed study's best setting for Video Pinball
PINBALL_REST = (149.0, 132.0)  # ball position while it waits on the plunger
PINBALL_MID_X = 80.0
LAUNCH_HORIZON = 16
DEFAULT_HORIZON = 100
# The same three as hybrid_agent.envs.PINBALL_NUDGE_ACTIONS (this module does not import envs;
# tests/test_pinball_rules.py checks the two agree).
PINBALL_NUDGES = ("UPFIRE", "RIGHTFIRE", "LEFTFIRE")
NUDGE_PENALTY = -50.0  # per nudge step, in game points; a bumper hit scores 100
# Flip when the ball is this low on its side of the table (the bare rule of the issue that
# asked for rules; thresholds chosen by benchmarks/videopinball_arms' rule sweep).
PINBALL_FLIP_Y = 160.0
# ``RulesPlanner(flip_eta=K)`` flips instead once the ball will reach the flipper line within K
# agent steps at its current speed (the describer's ``ball_eta``), and whenever it is
# PINBALL_LOW_Y low: ahead of a fast ball, later for a slow one. As scripts
# (benchmarks/videopinball_rule_screen) K = 2 scored above the height rule on two of three sets
# of games; as the planner it scored the same over an untrained executor, and at full strength
# over the shipped one the same as that executor alone (100 games: 69,004 against 69,931;
# benchmarks/RESULTS.md), so it is an option, not the default.
PINBALL_LOW_Y = 170.0
PINBALL_MAX_FLIP_ETA = 8.0  # the ball falls 8-12 px a step: 8 steps is the upper playfield
# A flipper already held up cannot flip: once the ball falls below this, drop the flippers
# (NOOP) so the flip rules below meet it with a real stroke.
PINBALL_READY_Y = 120.0
# An executor trained under these rules (its guide margin taught it their actions;
# PlanningContext.executor_guided_by == "rules") already follows them where it learned to, and
# where it departs from them its own values were usually right: overriding it cut the shipped
# model's score on validation games (seeds 2,000,000+i: 30,629 with the rules' +1 biases and the
# launch rule's random actions, 85,277 with biases of 0.1 and none; 10 games each,
# benchmarks/RESULTS.md). So for it the rules only break near-ties: a bias of 0.1 moves an action
# within a tenth of the Q-range of the best (see Strategy.action_bias), and the launch rule
# leaves the choice between DOWN and FIRE mostly to the executor. Not wholly: a greedy one may
# hold one of the two for ever (the shipped model, served with epsilon 0, never launched in 300
# steps), so the launch keeps the arms' executor epsilon of 0.05 instead of 0.5.
PINBALL_TIEBREAK_BIAS = 0.1
PINBALL_TIEBREAK_LAUNCH_EPSILON = 0.05
# Where the game can be copied (Strategy.lookahead), every step with the ball this low is first
# tried there: the executor's action for 3 steps then NOOP, 16 steps ahead (the ball falls
# 8-12 px a step, so a drain from here shows within the horizon); when that loses the ball,
# "wait 0-4 steps, raise both flippers (UP) for 3" is tried instead. Only the executor's choice
# that the copy shows losing a ball is replaced (benchmarks/RESULTS.md, "Lookahead").
PINBALL_LOOKAHEAD_Y = 140.0
PINBALL_LOOKAHEAD = {"horizon": 16, "hold": 3, "max_wait": 4}

# MountainCar: phi = weight * position. The goal is on the right, so a rising potential towards
# it gives a dense signal; being potential-based (Ng et al. 1999) it leaves the optimal policy
# unchanged. The mechanical energy 0.5*v^2 + g*sin(3x) would be the better potential but needs
# non-linear terms, which the reward vocabulary deliberately doesn't have. Weight 10 makes one
# step's shaping (|dx| <= 0.07) comparable to the -1 step reward without drowning it.
MOUNTAINCAR_POSITION_WEIGHT = 10.0

# Names of DQN hyperparameters used in suggestions (hybrid_agent.executor.DQNConfig fields,
# named as in Stable-Baselines3).
HP_EPS_END = "exploration_final_eps"
HP_EPS_FRACTION = "exploration_fraction"
HP_TARGET_UPDATE = "target_update_interval"
HP_DOUBLE_DQN = "double_dqn"


def game_of(env_id: str) -> str:
    """``"ALE/VideoPinball-v5"`` -> ``"VideoPinball"``; ``"CartPole-v1"`` -> ``"CartPole"``."""
    name = env_id.split("/", 1)[-1]
    return name.rsplit("-v", 1)[0]


def family_of(env_id: str) -> str:
    return "atari" if env_id.startswith("ALE/") else "classic_control"


def _known(names: Iterable[str], available: Iterable[str]) -> bool:
    return set(names) <= set(available)


class RulesPlanner:
    """Deterministic answers for all four capabilities; ``attempts=0`` (no HTTP)."""

    name = "rules"

    def __init__(
        self,
        *,
        tiebreak_bias: float = PINBALL_TIEBREAK_BIAS,
        flip_eta: float | None = None,
        zone_epsilon: float | None = None,
        lookahead: bool = True,
    ) -> None:
        # All four only shape the Video Pinball rules; knobs so that benchmarks/videopinball_arms
        # can measure them without patching. tiebreak_bias: over an executor that learned the
        # rules. flip_eta: None flips by height (PINBALL_FLIP_Y), K by steps to the flippers.
        # zone_epsilon: the executor's exploration while the ball falls to or sits near the
        # flippers (the flip and flippers-down rules); None keeps the executor's own. Measured at
        # 0 over the shipped executor: it cradles the ball on a held flipper until the step cap
        # (12 of 27 games; benchmarks/RESULTS.md), so None is the default. lookahead: False
        # sends no Strategy.lookahead (the rules alone).
        if not 0.0 < tiebreak_bias <= 1.0:
            raise ValueError(
                f"tiebreak_bias must be in (0, 1], got {tiebreak_bias}: 1 is the full-strength "
                "rule (the action at least ties the best), smaller only breaks near-ties"
            )
        if flip_eta is not None and not 0.0 < flip_eta <= PINBALL_MAX_FLIP_ETA:
            raise ValueError(
                f"flip_eta must be in (0, {PINBALL_MAX_FLIP_ETA:g}] agent steps, got {flip_eta}: "
                "flip once the ball will reach the flippers within that many steps "
                "(None: flip by height)"
            )
        if zone_epsilon is not None and not 0.0 <= zone_epsilon <= 1.0:
            raise ValueError(
                f"zone_epsilon must be in [0, 1], got {zone_epsilon}: the executor's random-action "
                "rate near the flippers (None: keep its own)"
            )
        self.tiebreak_bias = tiebreak_bias
        self.flip_eta = flip_eta
        self.zone_epsilon = zone_epsilon
        self.lookahead = lookahead

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        watch = Stopwatch()
        value = rules_strategy(
            ctx,
            tiebreak_bias=self.tiebreak_bias,
            flip_eta=self.flip_eta,
            zone_epsilon=self.zone_epsilon,
            lookahead=self.lookahead,
        )
        return Planned(value, self._call("strategy", watch, ctx.step))

    def reward_shaping(self, task: TaskInfo) -> Planned[RewardSpec]:
        watch = Stopwatch()
        return Planned(rules_reward_spec(task), self._call("reward_shaping", watch))

    def curriculum(self, task: TaskInfo) -> Planned[Curriculum]:
        watch = Stopwatch()
        return Planned(rules_curriculum(task), self._call("curriculum", watch))

    def analyze(self, digest: EpisodeDigest) -> Planned[Analysis]:
        watch = Stopwatch()
        return Planned(rules_analysis(digest), self._call("analyze", watch))

    @staticmethod
    def _call(capability: Capability, watch: Stopwatch, step: int | None = None) -> PlannerCall:
        return PlannerCall(
            capability=capability,
            backend="rules",
            latency_ms=watch.ms(),
            attempts=0,
            requested_at_step=step,
        )


# --------------------------------------------------------------------------- strategy


def rules_strategy(
    ctx: PlanningContext,
    *,
    tiebreak_bias: float,
    flip_eta: float | None,
    zone_epsilon: float | None,
    lookahead: bool = True,
) -> Strategy:
    if game_of(ctx.env_id) == "VideoPinball":
        strategy = _pinball_strategy(ctx, tiebreak_bias, flip_eta, zone_epsilon)
        look = _pinball_lookahead(ctx) if lookahead else None
        return strategy.model_copy(update={"lookahead": look}) if look else strategy
    if (
        family_of(ctx.env_id) == "atari"
        and ctx.event != "periodic"
        and _known(["FIRE"], ctx.action_names)
    ):
        # Many Atari games (Breakout, ...) wait for FIRE after a start or a lost life.
        return Strategy(
            action_bias={"FIRE": 1.0},
            horizon=LAUNCH_HORIZON,
            rationale="New ball or life: press FIRE to start play.",
        )
    # Classic control state changes every step; one bias held for a whole horizon would fight
    # the executor more often than help it, so the executor acts alone.
    return Strategy(horizon=DEFAULT_HORIZON, rationale="No rule applies; the executor acts alone.")


def _pinball_strategy(
    ctx: PlanningContext, tiebreak_bias: float, flip_eta: float | None, zone_epsilon: float | None
) -> Strategy:
    """Launch, then flip on the ball's side when it comes low (or, with ``flip_eta``, as it
    reaches the flippers); never nudge.

    One strategy for every event: its rules act at step rate on the describer's features, so
    asking again every N steps only renews it. For an executor trained under these rules the
    same rules come as tie-breakers (biases of ``tiebreak_bias``, ``PINBALL_TIEBREAK_BIAS`` unless
    the planner was built with another). With ``zone_epsilon`` the flip and flippers-down rules
    also set the executor's random-action rate while they hold. A rule is sent only where the
    environment has every feature it names (an old describer without the ball's position gets
    none); a client-side session that does not send one of them (``ball_eta``, say) makes that
    rule's comparison false, and the others still hold. Before any features are known, all
    rules are sent.
    """
    names = ctx.action_names
    safe = [a for a in names if a not in PINBALL_NUDGES]
    guided = ctx.executor_guided_by == RulesPlanner.name
    bias = tiebreak_bias if guided else 1.0
    rules: list[StrategyRule] = []
    if _known(["DOWN", "FIRE"], names):
        # The plunger needs DOWN then FIRE; random picks between the two launch within a few
        # steps whatever the executor's Q-values prefer.
        rules.append(
            StrategyRule(
                when=[Condition(feature="ball_on_plunger", op="==", value=1.0)],
                allowed_actions=["DOWN", "FIRE"],
                epsilon=PINBALL_TIEBREAK_LAUNCH_EPSILON if guided else 0.5,
                rationale="Ball on the plunger: pull (DOWN) and release (FIRE).",
            )
        )
    for side, op in (("LEFT", "<"), ("RIGHT", ">=")):
        if side not in names:
            continue
        flank = Condition(feature="ball_x", op=op, value=PINBALL_MID_X)
        flip = {side: bias}
        low = f"Ball low on the {side.lower()}: raise the {side.lower()} flipper."
        if flip_eta is None:
            rules.append(
                StrategyRule(
                    when=[Condition(feature="ball_y", op=">=", value=PINBALL_FLIP_Y), flank],
                    action_bias=flip,
                    epsilon=zone_epsilon,
                    rationale=low,
                )
            )
            continue
        rules += [
            StrategyRule(
                when=[Condition(feature="ball_eta", op="<=", value=flip_eta), flank],
                action_bias=flip,
                epsilon=zone_epsilon,
                rationale=f"Ball about to reach the flippers on the {side.lower()}: "
                f"raise the {side.lower()} flipper.",
            ),
            StrategyRule(
                when=[Condition(feature="ball_y", op=">=", value=PINBALL_LOW_Y), flank],
                action_bias=flip,
                epsilon=zone_epsilon,
                rationale=low,
            ),
        ]
    if "NOOP" in names:
        rules.append(
            StrategyRule(
                when=[
                    Condition(feature="ball_y", op=">=", value=PINBALL_READY_Y),
                    Condition(feature="ball_vy", op=">", value=0.0),
                ],
                action_bias={"NOOP": bias},
                epsilon=zone_epsilon,
                rationale="Ball falling towards the flippers: lower them, ready to strike.",
            )
        )
    known = env_features(ctx)
    if known:
        rules = [r for r in rules if _known((c.feature for c in r.when), known)]
    return Strategy(
        allowed_actions=safe if len(safe) < len(names) else None,
        rules=rules,
        horizon=DEFAULT_HORIZON,
        rationale="Launch from the plunger, flip on the ball's side when it is low; "
        "never nudge (held nudges tilt the table)."
        + (" The executor learned these rules: they only break near-ties." if guided else ""),
    )


def _pinball_lookahead(ctx: PlanningContext) -> Lookahead | None:
    """Try the executor's action on a copy of the game while the ball is low; when the copy
    loses the ball, try raising both flippers now or a few steps later (see PINBALL_LOOKAHEAD)."""
    known = env_features(ctx)
    if not _known(["UP", "NOOP"], ctx.action_names) or (known and "ball_y" not in known):
        return None
    return Lookahead(
        when=[Condition(feature="ball_y", op=">=", value=PINBALL_LOOKAHEAD_Y)],
        probe_actions=["UP"],
        idle_action="NOOP",
        rationale="Ball low: keep the executor's action unless a copy of the game loses the ball.",
        **PINBALL_LOOKAHEAD,
    )


def pinball_nudge_penalty(action_names: Iterable[str]) -> list[RewardTerm]:
    """A training-signal charge on each nudge action the env has (see the module notes)."""
    return [
        RewardTerm(signal="action", action=a, weight=NUDGE_PENALTY)
        for a in PINBALL_NUDGES
        if a in set(action_names)
    ]


# --------------------------------------------------------------------------- reward shaping


def rules_reward_spec(task: TaskInfo) -> RewardSpec:
    game = game_of(task.env_id)
    if game == "VideoPinball":
        # Measured: the -100 life penalty makes a tilted table (which seldom drains) look
        # good; the learner ends the return at a lost life instead (terminal_on_life_loss).
        return RewardSpec(
            terms=pinball_nudge_penalty(task.action_names),
            rationale="Charge 50 points per nudge step: held nudges tilt the table, which "
            "then scores nothing.",
        )
    if task.family == "atari" and task.has_lives:
        return RewardSpec(
            terms=[RewardTerm(signal="life_lost", weight=LIFE_LOST_PENALTY)],
            rationale="Penalise each lost life by 100 (the seed study's best setting).",
        )
    if game == "MountainCar" and "position" in task.features:
        return _mountaincar_spec(MOUNTAINCAR_POSITION_WEIGHT)
    return RewardSpec(rationale="The game's own reward is dense enough; no shaping.")


def _mountaincar_spec(weight: float) -> RewardSpec:
    return RewardSpec(
        terms=[RewardTerm(signal="potential", weight=weight, feature="position")],
        rationale="Potential-based shaping on position towards the goal (policy-invariant).",
    )


# --------------------------------------------------------------------------- curriculum


def rules_curriculum(task: TaskInfo) -> Curriculum:
    total = task.total_steps or DEFAULT_TOTAL_STEPS[task.family]
    game = game_of(task.env_id)
    if game == "MountainCar" and "position" in task.features:
        return _mountaincar_curriculum(task, total)
    if game == "CartPole" and "max_episode_steps" in task.env_overrides:
        return Curriculum(
            stages=[
                CurriculumStage(
                    name="short_episodes",
                    env_overrides={"max_episode_steps": 200},
                    budget_steps=_share(total, 0.3),
                    advance=AdvanceRule(metric="eval_mean_return", threshold=180.0),
                ),
                CurriculumStage(
                    name="full_episodes",
                    env_overrides={"max_episode_steps": 500},
                    budget_steps=_rest(total, 0.3),
                ),
            ],
            rationale="Learn to balance for 200 steps first, then for the full 500.",
        )
    if task.family == "atari" and "repeat_action_probability" in task.env_overrides:
        reward = rules_reward_spec(task)
        return Curriculum(
            stages=[
                CurriculumStage(
                    name="deterministic",
                    env_overrides={"repeat_action_probability": 0.0},
                    reward=reward,
                    budget_steps=_share(total, 0.5),
                ),
                CurriculumStage(
                    name="sticky",
                    env_overrides={"repeat_action_probability": 0.25},
                    reward=reward,
                    budget_steps=_rest(total, 0.5),
                ),
            ],
            rationale="Learn without sticky actions first, then under the v5 default of 0.25.",
        )
    return Curriculum(
        stages=[CurriculumStage(name="full", reward=rules_reward_spec(task), budget_steps=total)],
        rationale="No staged curriculum known for this environment: one full stage.",
    )


def _mountaincar_curriculum(task: TaskInfo, total: int) -> Curriculum:
    # Rewards are -1 per step; -180 means the car reaches the flag well before the 200-step cap.
    advance = AdvanceRule(metric="eval_mean_return", threshold=-180.0)
    return Curriculum(
        stages=[
            CurriculumStage(
                name="shaped",
                reward=_mountaincar_spec(MOUNTAINCAR_POSITION_WEIGHT),
                epsilon=0.3,
                budget_steps=_share(total, 0.4),
                advance=advance,
            ),
            CurriculumStage(
                name="less_shaping",
                reward=_mountaincar_spec(MOUNTAINCAR_POSITION_WEIGHT / 4),
                epsilon=0.1,
                budget_steps=_share(total, 0.3),
                advance=advance,
            ),
            CurriculumStage(
                name="raw",
                reward=RewardSpec(rationale="The game's own reward only."),
                budget_steps=_rest(total, 0.7),
            ),
        ],
        rationale="Shaped with more exploration, then less shaping, then the raw reward.",
    )


def _share(total: int, fraction: float) -> int:
    return max(100, int(total * fraction))


def _rest(total: int, used_fraction: float) -> int:
    return max(100, total - int(total * used_fraction))


# --------------------------------------------------------------------------- analysis


def rules_analysis(digest: EpisodeDigest) -> Analysis:
    suggestions: list[Suggestion] = []
    for kind in dict.fromkeys(f.kind for f in digest.findings):  # first occurrence order
        s = _suggestion(kind, digest)
        if s is not None and s not in suggestions and len(suggestions) < 10:
            suggestions.append(s)
    return Analysis(
        findings=list(digest.findings),
        suggestions=suggestions,
        narrative=_narrative(digest, suggestions)[:4000],
    )


def _nudge_suggestion(digest: EpisodeDigest) -> Suggestion | None:
    """Video Pinball whose dominant action is a nudge, or whose table sat tilted: charge for
    nudges (the reward spec a curriculum stage can apply between stages)."""
    if game_of(digest.env_id) != "VideoPinball":
        return None
    histogram = digest.action_histogram
    top = max(histogram, key=lambda a: histogram[a]) if histogram else None
    tilt = digest.features.get("tilted")
    if top not in PINBALL_NUDGES and (tilt is None or tilt.mean < 0.05):
        return None
    terms = pinball_nudge_penalty(digest.action_names)
    if not terms:
        return None
    shown = f"{tilt.mean:.0%}" if tilt is not None else "an unknown share"
    return Suggestion(
        target="reward_spec",
        reward_spec=RewardSpec(
            terms=terms, rationale="Charge 50 points per nudge step: held nudges tilt the table."
        ),
        rationale=f"The agent leans on {top} and the table was tilted on {shown} of the steps: "
        "a tilted table scores nothing, so charge for nudging.",
    )


def _suggestion(kind: str, digest: EpisodeDigest) -> Suggestion | None:
    if kind in ("action_collapse", "reward_drought"):
        nudge = _nudge_suggestion(digest)
        if nudge is not None:
            return nudge
    if kind == "action_collapse":
        return Suggestion(
            target="hyperparameters",
            hyperparameters={HP_EPS_END: 0.1, HP_EPS_FRACTION: 0.3},
            rationale="One action dominates: explore more and for longer.",
        )
    if kind == "early_death":
        if digest.lives_lost:
            term = RewardTerm(signal="life_lost", weight=LIFE_LOST_PENALTY)
        else:
            term = RewardTerm(signal="terminal", weight=-10.0)
        return Suggestion(
            target="reward_spec",
            reward_spec=RewardSpec(terms=[term]),
            rationale=f"Episodes end early: penalise {term.signal.replace('_', ' ')}.",
        )
    if kind == "reward_drought":
        if game_of(digest.env_id) == "MountainCar" and "position" in digest.features:
            return Suggestion(
                target="reward_spec",
                reward_spec=_mountaincar_spec(MOUNTAINCAR_POSITION_WEIGHT),
                rationale="No reward for long stretches: add potential shaping on position.",
            )
        return Suggestion(
            target="hyperparameters",
            hyperparameters={HP_EPS_FRACTION: 0.5},
            rationale="No reward for long stretches and no progress feature known: explore longer.",
        )
    if kind == "loop":
        return Suggestion(
            target="strategy",
            strategy=Strategy(epsilon=0.2, horizon=DEFAULT_HORIZON, rationale="Break the loop."),
            rationale="The agent repeats itself: inject exploration while acting.",
        )
    if kind == "q_overestimation":
        return Suggestion(
            target="hyperparameters",
            hyperparameters={HP_DOUBLE_DQN: True, HP_TARGET_UPDATE: 500},
            rationale="Q-values exceed realised returns: use double DQN and sync the target often.",
        )
    return None  # planner_fallback, strategy_no_effect, below_baseline, other: narrated only


_SEVERITY_ORDER = {"critical": 0, "warning": 1, "info": 2}


def _narrative(digest: EpisodeDigest, suggestions: list[Suggestion]) -> str:
    lines = [f"{digest.episodes} episode(s) of {digest.env_id}, {digest.total_steps} steps."]
    mean = digest.mean_raw_return
    if mean is not None:
        lines.append(f"Mean raw return {mean:.1f} over {len(digest.raw_returns)} episode(s).")
    if digest.baseline_mean_return is not None and mean is not None:
        rel = "above" if mean >= digest.baseline_mean_return else "below"
        lines.append(f"That is {rel} the baseline of {digest.baseline_mean_return:.1f}.")
    if digest.lives_lost:
        lines.append(f"Lives lost: {digest.lives_lost}.")
    if digest.planner_fallbacks:
        lines.append(f"Planner fell back to rules {digest.planner_fallbacks} time(s).")
    findings = sorted(digest.findings, key=lambda f: _SEVERITY_ORDER[f.severity])
    if findings:
        lines.append("Findings:")
        lines += [f"- [{f.severity}] {f.kind}: {f.summary}" for f in findings]
    else:
        lines.append("No failure patterns were detected.")
    if suggestions:
        lines.append("Suggestions:")
        lines += [f"- {s.target}: {s.rationale}" for s in suggestions]
    return "\n".join(lines)
