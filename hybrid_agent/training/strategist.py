"""A planner's strategies during training episodes: :class:`PlanningStrategist`.

The DQN's training loop drives the same per-episode :class:`~hybrid_agent.agent.Planning` that
:meth:`HybridAgent.run_episode <hybrid_agent.agent.HybridAgent.run_episode>` drives, through the
executor's :class:`~hybrid_agent.executor.strategist.Strategist` seam: a fresh ``Planning`` at
every training episode, a request every ``every_n`` steps and on ``episode_start`` and
``life_lost``, the context built by :meth:`HybridAgent.context`, every call handed to
``on_call``. Steps are the episode's (as in recorded episodes), so a call's
``requested_at_step`` / ``effective_step`` count from the episode's start.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid_agent.agent import HybridAgent, PlannerMode, Planning
from hybrid_agent.contracts import Planner, PlannerCall, PlanningContext, PlanningEvent, Strategy
from hybrid_agent.envs import describer_for
from hybrid_agent.executor.dqn import DQN


class PlanningStrategist:
    """Asks ``agent.planner`` for strategies while a DQN trains (a ``Strategist``).

    ``agent`` supplies the settings (cadence, mode, deadline, fallback, ``on_call``) and the
    context; its executor should be the training DQN's, so that the skills it reports are the
    ones acting. Call :meth:`close` when training is done: it records late answers and stops
    the async worker thread.
    """

    def __init__(self, agent: HybridAgent) -> None:
        self.agent = agent
        self.episodes = 0  # training episodes planned for
        self._planning: Planning | None = None
        self._rewards: list[float] = []  # this episode's raw rewards and actions
        self._actions: list[int] = []
        self._lives: int | None = None  # None for games without lives
        self._features: dict[str, float] | None = None  # this step's, when rules need them

    @classmethod
    def for_dqn(
        cls,
        dqn: DQN,
        planner: Planner,
        *,
        every_n: int = 100,
        mode: PlannerMode = "sync",
        deadline_s: float = 2.0,
        on_call: Callable[[PlannerCall], None] | None = None,
    ) -> PlanningStrategist:
        """A strategist for ``dqn``'s env and executor (``mode`` defaults to reproducible sync)."""
        agent = HybridAgent(
            executor=dqn.executor,
            planner=planner,
            env_id=dqn.env_id,
            action_names=dqn.action_names,
            describer=describer_for(dqn.env_id),
            every_n=every_n,
            mode=mode,
            deadline_s=deadline_s,
            on_call=on_call,
        )
        return cls(agent)

    def episode_start(
        self, env: gym.Env[Any, Any], obs: np.ndarray, info: Mapping[str, Any]
    ) -> None:
        self._finish()
        self._planning = self.agent.planning()
        self.episodes += 1
        self._rewards, self._actions = [], []
        lives = int(info.get("lives", 0))
        self._lives = lives if lives > 0 else None

    def before_step(self, env: gym.Env[Any, Any], obs: np.ndarray, step: int) -> Strategy | None:
        if self._planning is None:  # handed to learn mid-episode: plan from here on
            self.episode_start(env, obs, {})
        planning = self._planning
        assert planning is not None
        describer = self.agent.describer
        self._features = None

        def context(event: PlanningEvent, at: int) -> PlanningContext:
            # Features only when a request is due or rules need them: the describer may read
            # the emulator's RAM.
            features = describer.features(env, obs) if describer is not None else {}
            self._features = features
            return self.agent.context(
                event,
                at,
                features=features,
                lives=self._lives,
                rewards=self._rewards,
                actions=self._actions,
                current=planning.current,
            )

        strategy = planning.before_step(step, context)
        if strategy is not None and strategy.rules and describer is not None:
            if self._features is None:
                self._features = describer.features(env, obs)
        else:
            self._features = None
        return strategy

    def step_features(self) -> Mapping[str, float] | None:
        return self._features

    def after_step(self, reward: float, info: Mapping[str, Any], action: int) -> None:
        # The planner sees the game's own reward, as in recorded episodes
        # (ARCHITECTURE.md rule 5).
        self._rewards.append(float(info.get("raw_reward", reward)))
        self._actions.append(int(action))
        if self._lives is not None:
            self._lives = int(info.get("lives", self._lives))
        if info.get("life_lost", False) and self._planning is not None:
            self._planning.signal("life_lost")

    def close(self) -> None:
        """End the running episode's planning (records answers that arrived too late)."""
        self._finish()

    def _finish(self) -> None:
        if self._planning is not None:
            self._planning.finish()
            self._planning = None
