"""One run of planning, driven step by step: :class:`PlanningLoop`.

It is the agent step's planning (``hybrid_agent/executor/step.py``: ``AgentStep`` drives it
through the ``StepPlan`` Protocol), so every loop that puts a planner over an executor drives
this one class: episodes, the service's sessions and training. Per step, as the agent step
calls it::

    loop.begin(info, env=env, obs=obs)          # an episode starts
    planned = loop.before_step()                # strategy in force, features for its rules
    ...                                         # the executor decides under planned.strategy
    obs, reward, terminated, truncated, info = env.step(action)
    loop.after_step(action, reward, info, obs=obs)
    loop.finish()                               # the episode is over

A client-side env has no ``env.step`` here: its caller reports what followed with
:meth:`PlanningLoop.observe` and the action with :meth:`PlanningLoop.taken`.

A strategy is requested every ``cadence.every_n`` steps and on events (``episode_start``,
``life_lost``: ``info["life_lost"]``, or a drop in ``info["lives"]``).

- ``mode="async"``: the request runs on a worker thread and the step loop never waits. The
  answer takes effect at the first step after it arrives; until then the current strategy
  holds. If no answer has arrived ``deadline_s`` after the request, the fallback (rules)
  planner answers instead, recorded with source ``fallback:deadline``; the late answer is
  dropped (its call is still recorded, with ``effective_step`` None). At most one request is
  in flight, across episodes too: a request that falls due while an earlier one (abandoned at
  its deadline, or by the end of its episode) is still running is held until that one is done,
  so a client that restarts episodes fast cannot pile up calls. Meanwhile the fallback answers
  it at once (source ``fallback:held``), once per held request.
- ``mode="sync"``: the loop waits for each answer, which takes effect at the step it was asked
  for. With the LLM planner's reply cache this makes an episode replayable action for action.
  No deadline here (it would make replays timing-dependent); the LLM planner's own timeout,
  retries and fallback bound the wait.

A strategy lasts ``horizon`` steps; then the executor acts alone (recorded as ``expired``)
until the next answer. Without a planner nothing is asked.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import CancelledError, Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from time import monotonic
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from hybrid_agent.contracts import (
    Cadence,
    Planned,
    PlannedStep,
    Planner,
    PlannerCall,
    PlanningContext,
    PlanningEvent,
    Stopwatch,
    Strategy,
    StrategyChange,
)
from hybrid_agent.envs import Describer
from hybrid_agent.planner.rules import RulesPlanner

RECENT = 64  # rewards shown to the planner (actions: the last `every_n`, counted)
# How the loop measures the describer's features of each observation:
# - every_step: as each observation arrives; a describer that tracks motion across calls
#   (ball velocity) then sees every step;
# - on_demand: only when a request is due or the strategy's rules or lookahead need them
#   (training);
# - never: the caller sends them with each observation (a client-side Atari env).
Measure = Literal["every_step", "on_demand", "never"]


@dataclass
class _Pending:
    future: Future[Planned[Strategy]]
    ctx: PlanningContext
    asked_at: float


class PlanningLoop:
    """Strategy requests over episodes: when to ask, what arrived, what is in force, and what
    the planner is told (features, lives, recent rewards and actions).

    ``keep`` bounds the strategy changes and calls kept (a session may last for ever; they
    are trimmed to the newest ``keep``); None keeps an episode's all (its record needs them).
    ``on_call`` hears every call as it is recorded.
    """

    # Per episode (set by _reset):
    step: int  # the next step's index
    strategies: list[StrategyChange]
    calls: list[PlannerCall]
    _current: Strategy | None
    _since: int  # step at which `_current` took effect
    _last_request: int | None
    _event: PlanningEvent | None
    _lives: int | None
    _rewards: list[float]
    _actions: list[int]
    _window: int
    _env: gym.Env[Any, Any] | None
    _obs: Any
    _sent: Mapping[str, float]  # the caller's features, last sent
    _features: Mapping[str, float] | None  # of the current observation, once measured
    _held: bool  # a due request waits for the one in flight; the fallback answered it

    def __init__(
        self,
        *,
        planner: Planner | None,
        env_id: str,
        action_names: Sequence[str],
        skills: Sequence[str],
        describer: Describer | None,
        cadence: Cadence,
        fallback: Planner | None = None,
        measure: Measure = "every_step",
        keep: int | None = None,
        on_call: Callable[[PlannerCall], None] | None = None,
        executor_guided_by: str | None = None,
    ) -> None:
        self.planner = planner
        self.env_id = env_id
        self.action_names = list(action_names)
        self.skills = list(skills)
        self.describer = describer
        self.cadence = cadence
        self.fallback = fallback or RulesPlanner()
        self.measure: Measure = measure
        self.keep = keep
        self.on_call = on_call
        self.executor_guided_by = executor_guided_by  # told to the planner with every request
        # Strategies may name only these features (None: this env's are unknown).
        self.feature_names = describer.feature_names if describer is not None else None
        self._known = frozenset(self.feature_names or ())
        self._ranges = describer.feature_ranges if describer is not None else {}
        self._pool: ThreadPoolExecutor | None = None
        # The last request sent, kept past its episode: none is sent before it is done.
        self._inflight: Future[Planned[Strategy]] | None = None
        # Requests whose answer no longer takes effect (past their deadline, or their episode
        # ended): recorded when they are done, or as abandoned at the end.
        self._abandoned: list[_Pending] = []
        self._pending: _Pending | None = None
        self._recorded: PlannerCall | None = None  # the newest call recorded by before_step
        self._reset(0)

    # ------------------------------------------------------------------ the episode

    @property
    def current(self) -> Strategy | None:
        """The strategy in force (None: the executor acts alone)."""
        return self._current

    @property
    def lives(self) -> int | None:
        """Lives left, for games with lives (None otherwise)."""
        return self._lives

    def begin(
        self,
        info: Mapping[str, Any] | None = None,
        *,
        env: gym.Env[Any, Any] | None = None,
        obs: Any = None,
        step: int = 0,
    ) -> None:
        """Start an episode at ``obs`` of ``env`` (``info``: what its reset returned; a game
        has lives when it reports some there or later). ``step``: where the episode stands
        when planning joins it late. Ends the previous episode first (a call still running
        from it is not waited for: it is recorded when done, in this episode's calls)."""
        self.finish(wait=False)
        self._reset(step)
        self._env = env
        lives = int((info or {}).get("lives", 0))
        self._lives = lives if lives > 0 else None
        self._see(obs, None)

    def before_step(self, step: int | None = None) -> PlannedStep:
        """The strategy for the next action: apply what arrived, expire an old strategy, send
        a request if one is due. ``step`` overrides the loop's own count (the training loop
        counts the episode's steps itself)."""
        if step is not None:
            self.step = step
        step = self.step
        self.step += 1
        if self.planner is None:
            return PlannedStep(step, None, None, None)
        self._recorded = None
        if self._pending is not None:
            self._collect(step)
        if self._abandoned:  # late answers are recorded as they arrive (a session never ends)
            self._reap()
        if self._event is None and (
            self._last_request is None or step - self._last_request >= self.cadence.every_n
        ):
            self._event = "episode_start" if self._last_request is None else "periodic"
        if self._event is not None and self._pending is None:
            self._request(step)
        current = self._current
        if current is not None and step - self._since >= current.horizon:
            self._apply(step, None, "expired", step, 0.0)
            current = None
        source = self.strategies[-1].source if self.strategies else None
        # a lookahead's conditions read the features as rules do (a strategy may have only one)
        wanted = current is not None and (current.rules or current.lookahead is not None)
        features = self.features() if wanted else None
        return PlannedStep(step, current, source, features, self._recorded)

    def taken(self, action: int) -> None:
        """``action`` was taken at the step :meth:`before_step` answered."""
        _push(self._actions, int(action), self._window)

    def observe(
        self,
        obs: Any = None,
        *,
        reward: float | None = None,
        info: Mapping[str, Any] | None = None,
        features: Mapping[str, float] | None = None,
    ) -> None:
        """What followed the last action: the game's ``reward`` (None: not known), ``info``
        (``lives``, ``life_lost``) and the next observation, or the ``features`` of it that the
        caller measured (check them first with :meth:`check_features`)."""
        if reward is not None:
            _push(self._rewards, float(reward), self._window)
        if info:
            self._see_lives(info)
        self._see(obs, features)

    def check_features(self, features: Mapping[str, float]) -> None:
        """ValueError naming the features this env's describer doesn't have."""
        unknown = sorted(set(features) - self._known)
        if unknown:
            raise ValueError(
                f"features: unknown feature(s) {unknown}; this env has {self.feature_names or []}"
            )

    def after_step(
        self, action: int, reward: float, info: Mapping[str, Any], *, obs: Any = None
    ) -> float:
        """An env step: ``action`` gave ``reward`` (the training, maybe shaped, reward),
        ``info`` and ``obs``. Returns the game's own reward, which the planner sees
        (``info["raw_reward"]`` when shaped; ARCHITECTURE.md rule 5)."""
        raw = float(info.get("raw_reward", reward))
        self.taken(action)
        self.observe(obs, reward=raw, info=info)
        return raw

    def features(self) -> Mapping[str, float]:
        """The describer's features of the current observation (measured once, when first
        needed; the caller's, when it sent some; {} without a describer)."""
        if self._features is None:
            if self.describer is None or self.measure == "never":
                self._features = self._sent
            else:
                self._features = self.describer.features(self._env, self._obs)  # type: ignore[arg-type]
        return self._features

    def finish(self, *, wait: bool = True) -> None:
        """End the episode: record the calls of answers that arrived too late (effective step
        None), and stop the worker thread (the next episode gets a fresh one).

        ``wait``: wait up to ``cadence.finish_wait_s`` for calls still running and record
        each with its outcome; one still running then is recorded as ``abandoned``, with the
        time it had run. Without ``wait`` (a new episode of the same loop), calls still
        running stay pending and are recorded when done."""
        if self._pending is not None:
            self._abandoned.append(self._pending)
            self._pending = None
        if wait:
            until = monotonic() + self.cadence.finish_wait_s
            late, self._abandoned = self._abandoned, []
            for pending in late:
                self._settle(pending, max(0.0, until - monotonic()))
        else:
            self._reap()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    # ------------------------------------------------------------------ internals

    def _reap(self) -> None:
        """Record the late calls that are done; keep the others pending."""
        late, self._abandoned = self._abandoned, []
        for pending in late:
            if pending.future.done():
                self._settle(pending, 0.0)
            else:
                self._abandoned.append(pending)

    def _settle(self, pending: _Pending, timeout: float) -> None:
        """Record a late call once it is done (waiting up to ``timeout``), else as abandoned."""
        try:
            answer = pending.future.result(timeout=timeout)
        except FutureTimeout:
            self._record(self._abandoned_call(pending), None)
        except CancelledError:  # never started: nothing was sent
            pass
        except Exception:  # the fallback planner itself failed: it recorded nothing
            pass
        else:
            self._record(answer.call, None)

    def _abandoned_call(self, pending: _Pending) -> PlannerCall:
        assert self.planner is not None
        ran_s = monotonic() - pending.asked_at
        name = self.planner.name
        return PlannerCall(
            capability="strategy",
            # the Planner protocol's name; a planner of a test may go by another one
            backend="rules" if name == "rules" else "llm",
            latency_ms=ran_s * 1000.0,
            outcome="abandoned",
            fallback_reason=(
                f"abandoned: still running {ran_s:.1f} s after the request when its episode "
                f"ended (waited {self.cadence.finish_wait_s:g} s)"
            ),
            requested_at_step=pending.ctx.step,
        )

    def _reset(self, step: int) -> None:
        self.step = step
        self.strategies = []
        self.calls = []
        self._current = None
        self._since = 0
        self._last_request = None
        self._event = None
        self._lives = None
        self._rewards = []
        self._actions = []
        # The planner sees the last `every_n` actions and RECENT rewards: keep only those.
        self._window = 2 * max(self.cadence.every_n, RECENT)
        self._env = None
        self._obs = None
        self._sent = {}
        self._features = None
        self._held = False

    def _see(self, obs: Any, features: Mapping[str, float] | None) -> None:
        self._obs = obs
        if features is not None:
            self._sent = self._features = dict(features)
            return
        self._features = None
        if self.measure == "every_step" and obs is not None:
            self.features()

    def _see_lives(self, info: Mapping[str, Any]) -> None:
        lives = info.get("lives")
        if lives is not None and (self._lives is not None or int(lives) > 0):
            lost = self._lives is not None and int(lives) < self._lives
            self._lives = int(lives)
        else:
            lost = False
        if info.get("life_lost", lost):
            self._signal("life_lost")

    def _signal(self, event: PlanningEvent) -> None:
        """Ask at the next step (``life_lost`` wins over ``periodic``)."""
        if self._event != "episode_start":
            self._event = event

    def _context(self, event: PlanningEvent, step: int) -> PlanningContext:
        """What the planner is told at ``step``."""
        recent = np.bincount(
            np.asarray(self._actions[-self.cadence.every_n :], dtype=np.int64),
            minlength=len(self.action_names),
        )
        return PlanningContext(
            env_id=self.env_id,
            event=event,
            step=step,
            features=dict(self.features()),
            feature_ranges=self._ranges,
            lives=self._lives,
            recent_rewards=self._rewards[-RECENT:],
            recent_actions={n: int(c) for n, c in zip(self.action_names, recent, strict=False)},
            action_names=self.action_names,
            skills=self.skills,
            current=self._current,
            executor_guided_by=self.executor_guided_by,
        )

    def _request(self, step: int) -> None:
        assert self.planner is not None and self._event is not None
        if self._inflight is not None and not self._inflight.done():
            self._hold(step)
            return
        ctx = self._context(self._event, step)
        self._event = None
        self._last_request = step
        self._held = False
        if self.cadence.mode == "sync":
            self._take(step, self._ask(self.planner, ctx), ctx)
            return
        if self._pool is None:  # one worker: answers stay in order
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._inflight = self._pool.submit(self._ask, self.planner, ctx)
        self._pending = _Pending(self._inflight, ctx, monotonic())

    def _hold(self, step: int) -> None:
        """The request due at ``step`` waits (its event stays set, so it goes out at the first
        step after the running call is done); the fallback answers it now, once."""
        assert self.planner is not None and self._event is not None
        if self._held:
            return
        self._held = True
        ctx = self._context(self._event, step)
        reason = f"held: an earlier request to {self.planner.name} is still running"
        self._take(step, self._fallback_answer(ctx, None, reason), ctx)

    def _collect(self, step: int) -> None:
        assert self._pending is not None and self.planner is not None
        pending = self._pending
        if pending.future.done():
            self._pending = None
            self._take(step, pending.future.result(), pending.ctx)
        elif monotonic() - pending.asked_at > self.cadence.deadline_s:
            self._pending = None
            self._abandoned.append(pending)
            deadline = self.cadence.deadline_s
            reason = f"deadline: no answer from {self.planner.name} within {deadline:g} s"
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
        problems = answer.value.problems(self.action_names, self.skills, self.feature_names)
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
        self._recorded = call
        if self.on_call is not None:
            self.on_call(call)
        self._trim()

    def _apply(
        self,
        step: int,
        strategy: Strategy | None,
        source: str,
        requested_at: int,
        latency_ms: float,
    ) -> None:
        self._current = strategy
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
        self._trim()

    def _trim(self) -> None:
        """Past ``2 * keep``: keep the newest ``keep`` changes and calls (no one reads the
        older ones; late answers are recorded, not kept, as they arrive: ``_reap``)."""
        keep = self.keep
        if keep is None:
            return
        for history in (self.strategies, self.calls):
            if len(history) > 2 * keep:
                del history[: len(history) - keep]


def _push(history: list[Any], value: Any, window: int) -> None:
    history.append(value)
    if len(history) > window:  # amortised: trimmed to half the window at a time
        del history[: len(history) - window // 2]


def _reason(call: PlannerCall) -> str:
    """A short reason word for a fallback's source label ("timeout", "budget", ...)."""
    reason = (call.fallback_reason or "unknown").split(":", 1)[0].split()[0]
    return reason[:32]
