"""Stepping sessions: an executor (and optionally a planner and a server-side env) kept in memory
between requests.

Nothing is written to the database per action: a session lives in this process until it is
closed or has been idle for ``ttl_s``. Each session has its own lock, so concurrent requests to
one session are serialised while different sessions act independently.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from api.executors import ResolvedModel
from hybrid_agent.agent import RECENT, HybridAgent, PlannerMode, Planning
from hybrid_agent.contracts import Planner, PlannerCall, PlanningContext, PlanningEvent, Strategy
from hybrid_agent.envs import Describer, describer_for, env_family, make_env
from hybrid_agent.executor.executor import ActResult
from hybrid_agent.planner.rules import RulesPlanner
from hybrid_agent.store.models import new_id

MAX_HISTORY = 64  # strategy changes and planner calls a session keeps (it stores none)


class SessionLimitError(RuntimeError):
    """Too many open sessions."""


class EpisodeOverError(RuntimeError):
    """``step`` on a server-side env whose episode has ended (reset it first)."""


@dataclass
class ActOutcome:
    """What one act or step decided, with the strategy that was in force."""

    result: ActResult
    step: int
    strategy: Strategy | None
    strategy_source: str | None


@dataclass
class StepOutcome:
    decision: ActOutcome
    action: int  # the action taken: the executor's, or the caller's override
    reward: float
    terminated: bool
    truncated: bool
    lives: int
    life_lost: bool
    observation: np.ndarray


@dataclass
class Session:
    """One caller's acting state. Use :meth:`act` (client env) or :meth:`step` (server env)."""

    id: str
    model: ResolvedModel
    agent: HybridAgent
    env: gym.Env[Any, Any] | None
    describer: Describer | None
    seed: int
    planner_kind: str | None
    created_at: float = field(default_factory=time.time)
    last_used: float = field(default_factory=time.monotonic)
    lock: threading.Lock = field(default_factory=threading.Lock)
    step_count: int = field(default=0, init=False)
    episode_return: float = field(default=0.0, init=False)
    done: bool = field(default=False, init=False)
    obs: np.ndarray | None = field(default=None, init=False)
    planning: Planning | None = field(default=None, init=False)
    _features: dict[str, float] = field(default_factory=dict, init=False)
    _lives: int | None = field(default=None, init=False)
    _rewards: list[float] = field(default_factory=list, init=False)
    _actions: list[int] = field(default_factory=list, init=False)

    @property
    def client_env(self) -> bool:
        return self.env is None

    def start_episode(self, seed: int | None = None) -> None:
        """Begin a new episode: reset the server env (if any) and the planning state."""
        if self.planning is not None:
            self.planning.finish()
        self.planning = self.agent.planning() if self.planner_kind is not None else None
        self.step_count = 0
        self.episode_return = 0.0
        self.done = False
        self._rewards.clear()
        self._actions.clear()
        self._features = {}
        self._lives = None
        if self.env is not None:
            self.obs, info = self.env.reset(seed=self.seed if seed is None else seed)
            self._lives = int(info.get("lives", 0)) or None
            self._observe(self.obs)

    def act(
        self,
        obs: np.ndarray,
        *,
        reward: float | None = None,
        lives: int | None = None,
        episode_start: bool = False,
        features: dict[str, float] | None = None,
    ) -> ActOutcome:
        """Decide for an observation of the caller's env (``reward``: for the last action).

        ``features``: the describer's features of this observation, measured by the caller
        (a client-side Atari env has no emulator here to read); strategies' rules use them
        and so does the planner. ValueError names an unknown feature.
        """
        if features is not None:
            known = self.agent.describer.feature_names if self.agent.describer else []
            unknown = sorted(set(features) - set(known))
            if unknown:
                raise ValueError(f"features: unknown feature(s) {unknown}; this env has {known}")
        if episode_start and self.step_count > 0:
            self.start_episode()
        if reward is not None:
            self._rewards.append(float(reward))
            self.episode_return += float(reward)
        if lives is not None:
            if self._lives is not None and lives < self._lives and self.planning is not None:
                self.planning.signal("life_lost")
            self._lives = lives
        if features is not None:
            self._features = dict(features)
        else:
            self._observe(obs)
        decision = self._decide(obs)
        self._taken(decision.result.action)
        return decision

    def step(self, action: int | None = None) -> StepOutcome:
        """Act on the server env (``action`` overrides the executor's choice) and step it."""
        if self.env is None or self.obs is None:
            raise EpisodeOverError("this session has no server-side env; use act")
        if self.done:
            raise EpisodeOverError("the episode has ended; reset the session to play again")
        decision = self._decide(self.obs)
        chosen = decision.result.action if action is None else action
        self._taken(chosen)
        self.obs, reward, terminated, truncated, info = self.env.step(chosen)
        raw = float(info.get("raw_reward", reward))
        self._rewards.append(raw)
        self.episode_return += raw
        self._lives = int(info.get("lives", 0)) or None
        life_lost = bool(info.get("life_lost", False))
        if life_lost and self.planning is not None:
            self.planning.signal("life_lost")
        self._observe(self.obs)
        self.done = bool(terminated or truncated)
        return StepOutcome(
            decision=decision,
            action=chosen,
            reward=raw,
            terminated=bool(terminated),
            truncated=bool(truncated),
            lives=int(info.get("lives", 0)),
            life_lost=life_lost,
            observation=self.obs,
        )

    def close(self) -> None:
        if self.planning is not None:
            self.planning.finish()
        if self.env is not None:
            self.env.close()
        close = getattr(self.agent.planner, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------------------ internals

    def _observe(self, obs: np.ndarray) -> None:
        # Features are only read by the planner: a session without one skips the describer.
        if self.describer is not None and self.planning is not None:
            self._features = self.describer.features(self.env, obs)  # type: ignore[arg-type]

    def _context(self, event: PlanningEvent, step: int) -> PlanningContext:
        assert self.planning is not None
        return self.agent.context(
            event,
            step,
            features=self._features,
            lives=self._lives,
            rewards=self._rewards,
            actions=self._actions,
            current=self.planning.current,
        )

    def _decide(self, obs: np.ndarray) -> ActOutcome:
        strategy = None
        source = None
        if self.planning is not None:
            strategy = self.planning.before_step(self.step_count, self._context)
            if self.planning.strategies:
                source = self.planning.strategies[-1].source
            _trim(self.planning)
        features = self._features if strategy is not None and strategy.rules else None
        result = self.agent.executor.act(
            obs, strategy, explore=self.agent.explore, features=features
        )
        decision = ActOutcome(result, self.step_count, strategy, source)
        self.step_count += 1
        return decision

    def _taken(self, action: int) -> None:
        self._actions.append(action)
        # The planner sees the last `every_n` actions and RECENT rewards: keep only those.
        keep = 2 * max(self.agent.every_n, RECENT)
        for history in (self._actions, self._rewards):
            if len(history) > keep:
                del history[: len(history) - keep // 2]


def _trim(planning: Planning) -> None:
    """A session may last for ever: keep only recent strategy changes and planner calls (no
    one reads the older ones), and forget late answers that already arrived."""
    for history in (planning.strategies, planning.calls):
        if len(history) > 2 * MAX_HISTORY:
            del history[: len(history) - MAX_HISTORY]
    abandoned = planning._abandoned
    if len(abandoned) > 2 * MAX_HISTORY:
        planning._abandoned = [f for f in abandoned if not f.done()][-MAX_HISTORY:]


class SessionManager:
    """Open sessions by id, with an idle timeout and a cap on how many may be open."""

    def __init__(self, *, ttl_s: float = 900.0, max_sessions: int = 256) -> None:
        self.ttl_s = ttl_s
        self.max_sessions = max_sessions
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sessions)

    def open(
        self,
        *,
        model: ResolvedModel,
        planner: Planner | None,
        client_env: bool,
        seed: int,
        every_n: int,
        mode: PlannerMode,
        deadline_s: float,
        explore: float | None,
        on_call: Callable[[PlannerCall], None] | None = None,
    ) -> Session:
        self.expire()
        if len(self._sessions) >= self.max_sessions:
            raise SessionLimitError(
                f"{self.max_sessions} sessions are open; close one (DELETE) or wait for idle "
                f"ones to expire after {self.ttl_s:g} s"
            )
        env_id = model.env_id
        env = None if client_env else make_env(env_id, seed=seed, **model.env_overrides)
        # Client-side Atari envs can't be described here (features come from the emulator's
        # RAM): the caller sends them with each act. The agent still knows their names.
        describer = (
            describer_for(env_id)
            if env is not None or env_family(env_id) == "classic_control"
            else None
        )
        agent = HybridAgent(
            executor=model.executor(seed=seed),
            planner=planner if planner is not None else RulesPlanner(),  # unused without one
            env_id=env_id,
            action_names=model.action_names,
            describer=describer if describer is not None else describer_for(env_id),
            every_n=every_n,
            mode=mode,
            deadline_s=deadline_s,
            explore=explore,
            on_call=on_call,
        )
        session = Session(
            id=new_id(),
            model=model,
            agent=agent,
            env=env,
            describer=describer,
            seed=seed,
            planner_kind=planner.name if planner is not None else None,
        )
        session.start_episode()
        with self._lock:
            self._sessions[session.id] = session
        return session

    def get(self, session_id: str) -> Session:
        """The open session (``KeyError`` if unknown or expired); marks it used."""
        session = self._sessions.get(session_id)
        now = time.monotonic()
        if session is None or now - session.last_used > self.ttl_s:
            if session is not None:
                self.close(session_id)
            raise KeyError(session_id)
        session.last_used = now
        return session

    def close(self, session_id: str) -> bool:
        with self._lock:
            session = self._sessions.pop(session_id, None)
        if session is None:
            return False
        with session.lock:
            session.close()
        return True

    def expire(self) -> int:
        """Close sessions idle for longer than ``ttl_s``; return how many."""
        cutoff = time.monotonic() - self.ttl_s
        idle = [sid for sid, s in list(self._sessions.items()) if s.last_used < cutoff]
        return sum(self.close(sid) for sid in idle)

    def close_all(self) -> None:
        for sid in list(self._sessions):
            self.close(sid)
