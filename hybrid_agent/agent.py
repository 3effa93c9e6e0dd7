"""The hierarchical loop: the executor acts on every step, the planner is asked every N steps.

A strategy is requested every ``every_n`` steps and on events (``episode_start``, ``life_lost``).

- ``mode="async"`` (default): the request runs on a worker thread and the step loop never
  waits. The answer takes effect at the first step after it arrives; until then the current
  strategy holds. If no answer has arrived ``deadline_s`` after the request, the fallback
  (rules) planner answers instead, recorded with source ``fallback:deadline``; the late answer
  is dropped (its call is still recorded, with ``effective_step`` None).
- ``mode="sync"``: the loop waits for each answer, which takes effect at the step it was asked
  for. With the LLM planner's reply cache this makes an episode replayable action for action.
  No agent-level deadline here (it would make replays timing-dependent); the LLM planner's own
  timeout, retries and fallback bound the wait.

A strategy lasts ``horizon`` steps; then the executor acts alone (recorded as ``expired``)
until the next answer. :class:`Planning` holds this per-episode state and is shared by
:meth:`HybridAgent.run_episode` and the service's stepping sessions, which drive it one
observation at a time.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from time import monotonic
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import (
    STEP_ARRAYS,
    EpisodeRecord,
    Planned,
    Planner,
    PlannerCall,
    PlanningContext,
    PlanningEvent,
    Stopwatch,
    Strategy,
    StrategyChange,
)
from hybrid_agent.envs import Describer
from hybrid_agent.executor.executor import Executor
from hybrid_agent.planner.rules import RulesPlanner

PlannerMode = Literal["async", "sync"]
NO_PLANNER = "none"  # the planner name recorded when the executor acts alone
RECENT = 64  # rewards and actions shown to the planner
MAX_VIDEO_FRAMES = 4000  # frames kept in memory; longer episodes keep every 2nd, 4th... frame


class EpisodeCancelled(Exception):
    """``should_stop`` asked the loop to stop before the episode ended."""


def obs_hash(obs: np.ndarray) -> int:
    """A 64-bit hash of an observation's bytes (for loop detection)."""
    data = np.ascontiguousarray(obs)
    return int.from_bytes(hashlib.blake2b(data.data, digest_size=8).digest(), "little")


@dataclass
class _Pending:
    future: Future[Planned[Strategy]]
    ctx: PlanningContext
    asked_at: float


@dataclass
class Planning:
    """One episode's strategy requests: when to ask, what arrived, what is in force.

    Call :meth:`before_step` once per step, before the executor acts; it returns the strategy
    in force for that step. ``pool`` runs async requests (one worker keeps answers in order).
    """

    planner: Planner
    action_names: list[str]
    skills: list[str]
    features: list[str] | None = None  # describer feature names rules may use; None = unknown
    every_n: int = 100
    mode: PlannerMode = "async"
    deadline_s: float = 2.0
    fallback: Planner = field(default_factory=RulesPlanner)
    pool: ThreadPoolExecutor | None = None
    on_call: Callable[[PlannerCall], None] | None = None

    current: Strategy | None = field(default=None, init=False)
    strategies: list[StrategyChange] = field(default_factory=list, init=False)
    calls: list[PlannerCall] = field(default_factory=list, init=False)
    _since: int = field(default=0, init=False)  # step at which `current` took effect
    _last_request: int | None = field(default=None, init=False)
    _event: PlanningEvent | None = field(default=None, init=False)
    _pending: _Pending | None = field(default=None, init=False)
    _abandoned: list[Future[Planned[Strategy]]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if self.mode == "async" and self.pool is None:
            self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")

    def signal(self, event: PlanningEvent) -> None:
        """Ask for a strategy at the next step (``life_lost`` wins over ``periodic``)."""
        if self._event != "episode_start":
            self._event = event

    def before_step(
        self, step: int, context: Callable[[PlanningEvent, int], PlanningContext]
    ) -> Strategy | None:
        """Apply what arrived, expire an old strategy, send a request if one is due."""
        if self._pending is not None:
            self._collect(step)
        if self._event is None and (
            self._last_request is None or step - self._last_request >= self.every_n
        ):
            self._event = "episode_start" if self._last_request is None else "periodic"
        if self._event is not None and self._pending is None:
            ctx = context(self._event, step)
            self._event = None
            self._last_request = step
            if self.mode == "sync":
                self._take(step, self._ask(self.planner, ctx), ctx)
            else:
                assert self.pool is not None
                future = self.pool.submit(self._ask, self.planner, ctx)
                self._pending = _Pending(future, ctx, monotonic())
        if self.current is not None and step - self._since >= self.current.horizon:
            self._apply(step, None, "expired", step, 0.0)
        return self.current

    def finish(self) -> None:
        """Record the calls of answers that arrived too late; stop the worker thread."""
        if self._pending is not None:
            self._abandoned.append(self._pending.future)
            self._pending = None
        for future in self._abandoned:
            if future.done() and future.exception() is None:
                self._record(future.result().call, None)
        self._abandoned.clear()
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ internals

    def _collect(self, step: int) -> None:
        assert self._pending is not None
        pending = self._pending
        if pending.future.done():
            self._pending = None
            self._take(step, pending.future.result(), pending.ctx)
        elif monotonic() - pending.asked_at > self.deadline_s:
            self._pending = None
            self._abandoned.append(pending.future)
            reason = f"deadline: no answer from {self.planner.name} within {self.deadline_s:g} s"
            answer = self._fallback_answer(pending.ctx, None, reason)
            self._take(step, answer, pending.ctx, source="fallback:deadline")

    def _fallback_answer(
        self, ctx: PlanningContext, call: PlannerCall | None, reason: str
    ) -> Planned[Strategy]:
        """The fallback's strategy, recorded on ``call`` (default: the fallback's own call)."""
        rules = self.fallback.strategy(ctx)
        update = {"outcome": "fallback", "fallback_reason": reason[:500]}
        return Planned(rules.value, (call or rules.call).model_copy(update=update))

    def _ask(self, planner: Planner, ctx: PlanningContext) -> Planned[Strategy]:
        watch = Stopwatch()
        try:
            answer = planner.strategy(ctx)
        except Exception as e:  # a planner bug must not end the episode: rules answer
            if planner is self.fallback:
                raise
            answer = self._fallback_answer(ctx, None, f"error: {e!r}")
        problems = answer.value.problems(self.action_names, self.skills, self.features)
        if problems and planner is not self.fallback:
            # Names the env or the registry doesn't know: the call (and its tokens) stays on
            # record, the rules answer instead.
            answer = self._fallback_answer(ctx, answer.call, "invalid: " + "; ".join(problems))
        update: dict[str, Any] = {"requested_at_step": ctx.step}
        if answer.call.latency_ms == 0.0:
            update["latency_ms"] = watch.ms()
        return Planned(answer.value, answer.call.model_copy(update=update))

    def _take(
        self,
        step: int,
        answer: Planned[Strategy],
        ctx: PlanningContext,
        source: str | None = None,
    ) -> None:
        call = answer.call
        if source is None:
            source = call.backend if call.outcome != "fallback" else "fallback:" + _reason(call)
        self._record(call, step)
        self._apply(step, answer.value, source, ctx.step, call.latency_ms)

    def _record(self, call: PlannerCall, effective_step: int | None) -> None:
        call = call.model_copy(update={"effective_step": effective_step})
        self.calls.append(call)
        if self.on_call is not None:
            self.on_call(call)

    def _apply(
        self,
        step: int,
        strategy: Strategy | None,
        source: str,
        requested_at: int,
        latency_ms: float,
    ) -> None:
        self.current = strategy
        self._since = step
        self.strategies.append(
            StrategyChange(
                step=step,
                strategy=strategy if strategy is not None else Strategy(rationale="expired"),
                source=source,
                requested_at_step=requested_at,
                latency_ms=latency_ms,
            )
        )


def _reason(call: PlannerCall) -> str:
    """A short reason word for a fallback's source label ("timeout", "budget", ...)."""
    reason = (call.fallback_reason or "unknown").split(":", 1)[0].split()[0]
    return reason[:32]


class _StepLog:
    """Per-step values as Python lists, turned into the STEP_ARRAYS dtypes at the end."""

    def __init__(self, feature_names: list[str]) -> None:
        self.columns: dict[str, list[Any]] = {k: [] for k in STEP_ARRAYS}
        self.features: dict[str, list[float]] = {k: [] for k in feature_names}

    def add(
        self,
        *,
        action: int,
        reward: float,
        shaped: float,
        lives: int,
        q: np.ndarray,
        obs_hash_value: int,
        features: dict[str, float],
    ) -> None:
        c = self.columns
        c["actions"].append(action)
        c["rewards"].append(reward)
        c["shaped_rewards"].append(shaped)
        c["lives"].append(lives)
        c["q_max"].append(float(q.max()))
        c["q_mean"].append(float(q.mean()))
        c["q_taken"].append(float(q[action]))
        c["obs_hash"].append(obs_hash_value)
        for name, values in self.features.items():
            values.append(features.get(name, float("nan")))

    def arrays(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        steps = {k: np.asarray(v, dtype=STEP_ARRAYS[k]) for k, v in self.columns.items()}
        feats = {k: np.asarray(v, dtype=np.float32) for k, v in self.features.items()}
        return steps, feats


class _Frames:
    """RGB frames with bounded memory: past ``limit`` frames, every other one is dropped."""

    def __init__(self, limit: int = MAX_VIDEO_FRAMES) -> None:
        self.frames: list[np.ndarray] = []
        self.stride = 1
        self.limit = limit
        self._count = 0

    def add(self, frame: Any) -> None:
        if frame is not None and self._count % self.stride == 0:
            self.frames.append(np.asarray(frame, dtype=np.uint8))
            if len(self.frames) >= self.limit:
                self.frames = self.frames[::2]
                self.stride *= 2
        self._count += 1


class HybridAgent:
    """Runs episodes: ``executor`` acts every step, ``planner`` directs it every N steps
    (``planner=None``: the executor acts alone, recorded as planner ``"none"``)."""

    def __init__(
        self,
        *,
        executor: Executor,
        planner: Planner | None,
        env_id: str,
        action_names: list[str],
        describer: Describer | None = None,
        every_n: int = 100,
        mode: PlannerMode = "async",
        deadline_s: float = 2.0,
        fallback: Planner | None = None,
        explore: float | None = None,
        on_call: Callable[[PlannerCall], None] | None = None,
    ) -> None:
        if mode not in ("async", "sync"):
            raise ValueError(f"mode must be 'async' or 'sync', not {mode!r}")
        if every_n < 1:
            raise ValueError(f"every_n must be >= 1, not {every_n}")
        self.executor = executor
        self.planner = planner
        self.env_id = env_id
        self.action_names = list(action_names)
        self.describer = describer
        self.every_n = every_n
        self.mode: PlannerMode = mode
        self.deadline_s = deadline_s
        self.fallback = fallback or RulesPlanner()
        self.explore = explore
        self.on_call = on_call

    def planning(self) -> Planning:
        """Fresh per-episode planning state with this agent's settings."""
        if self.planner is None:
            raise ValueError("planning: this agent has no planner")
        return Planning(
            planner=self.planner,
            action_names=self.action_names,
            skills=list(self.executor.skills),
            features=self.describer.feature_names if self.describer is not None else None,
            every_n=self.every_n,
            mode=self.mode,
            deadline_s=self.deadline_s,
            fallback=self.fallback,
            on_call=self.on_call,
        )

    def context(
        self,
        event: PlanningEvent,
        step: int,
        *,
        features: dict[str, float],
        lives: int | None,
        rewards: list[float],
        actions: list[int],
        current: Strategy | None,
    ) -> PlanningContext:
        """What the planner is told at ``step``."""
        recent = np.bincount(
            np.asarray(actions[-self.every_n :], dtype=np.int64), minlength=len(self.action_names)
        )
        return PlanningContext(
            env_id=self.env_id,
            event=event,
            step=step,
            features=features,
            feature_ranges=self.describer.feature_ranges if self.describer is not None else {},
            lives=lives,
            recent_rewards=rewards[-RECENT:],
            recent_actions={n: int(c) for n, c in zip(self.action_names, recent, strict=False)},
            action_names=self.action_names,
            skills=list(self.executor.skills),
            current=current,
        )

    def run_episode(
        self,
        env: gym.Env[Any, Any],
        *,
        seed: int | None = None,
        max_steps: int | None = None,
        record_frames: bool = False,
        model: str | None = None,
        untrained: bool = False,
        should_stop: Callable[[], bool] | None = None,
    ) -> EpisodeRecord:
        """Play one episode of ``env`` (reset with ``seed``) and return its record.

        ``record_frames`` needs ``env`` made with ``render_mode="rgb_array"``. ``max_steps``
        ends the episode early (recorded as truncated). ``should_stop`` is polled every step;
        when it returns True the episode is abandoned with :class:`EpisodeCancelled`.
        """
        obs, info = env.reset(seed=seed)
        has_lives = int(info.get("lives", 0)) > 0
        feature_names = self.describer.feature_names if self.describer is not None else []
        log = _StepLog(feature_names)
        frames = _Frames() if record_frames else None
        if frames is not None:
            frames.add(env.render())
        planning = self.planning() if self.planner is not None else None
        rewards: list[float] = log.columns["rewards"]
        actions: list[int] = log.columns["actions"]
        features = self.describer.features(env, obs) if self.describer is not None else {}
        lives = int(info.get("lives", 0))
        terminated = truncated = False

        def context(event: PlanningEvent, step: int) -> PlanningContext:
            return self.context(
                event,
                step,
                features=features,
                lives=lives if has_lives else None,
                rewards=rewards,
                actions=actions,
                current=planning.current if planning is not None else None,
            )

        step = 0
        try:
            while not (terminated or truncated):
                if max_steps is not None and step >= max_steps:
                    truncated = True
                    break
                if should_stop is not None and should_stop():
                    raise EpisodeCancelled(f"stopped at step {step}")
                strategy = planning.before_step(step, context) if planning is not None else None
                result = self.executor.act(obs, strategy, explore=self.explore, features=features)
                hashed = obs_hash(obs)
                obs, reward, terminated, truncated, info = env.step(result.action)
                lives = int(info.get("lives", 0))
                if self.describer is not None:
                    features = self.describer.features(env, obs)
                log.add(
                    action=int(result.action),
                    reward=float(info.get("raw_reward", reward)),
                    shaped=float(reward),
                    lives=lives if has_lives else -1,
                    q=np.asarray(result.q_values),
                    obs_hash_value=hashed,
                    features=features,
                )
                if frames is not None:
                    frames.add(env.render())
                if info.get("life_lost", False) and planning is not None:
                    planning.signal("life_lost")
                step += 1
        finally:
            if planning is not None:
                planning.finish()
        steps, feats = log.arrays()
        return EpisodeRecord(
            env_id=self.env_id,
            model=model,
            planner=self.planner.name if self.planner is not None else NO_PLANNER,
            seed=seed,
            steps=steps,
            features=feats,
            action_names=self.action_names,
            terminated=bool(terminated),
            truncated=bool(truncated),
            strategies=planning.strategies if planning is not None else [],
            planner_calls=planning.calls if planning is not None else [],
            frames=frames.frames if frames is not None else None,
            untrained_executor=untrained,
        )
