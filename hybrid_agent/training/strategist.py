"""A planner's strategies during training episodes: :class:`PlanningStrategist`.

The DQN's training loop drives the same :class:`~hybrid_agent.planning.PlanningLoop` that
:meth:`HybridAgent.run_episode <hybrid_agent.agent.HybridAgent.run_episode>` and the service's
sessions drive, through the executor's :class:`~hybrid_agent.executor.strategist.Strategist`
seam: ``begin`` at every training episode, then ``before_step`` / ``after_step`` around each env
step. Steps are the episode's (as in recorded episodes), so a call's ``requested_at_step`` /
``effective_step`` count from the episode's start. Features are measured only when a request is
due or the strategy's rules need them (the describer may read the emulator's RAM).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from hybrid_agent.agent import HybridAgent
from hybrid_agent.contracts import Cadence, Planner, PlannerCall, Strategy
from hybrid_agent.executor.dqn import DQN

TRAINING_CADENCE = Cadence(mode="sync")  # reproducible: a job is a function of its spec


class PlanningStrategist:
    """Asks ``agent.planner`` for strategies while a DQN trains (a ``Strategist``).

    ``agent`` supplies the planner and its settings; its executor should be the training
    DQN's, so that the skills it reports are the ones acting. Call :meth:`close` when training
    is done: it records late answers and stops the async worker thread.
    """

    def __init__(self, agent: HybridAgent) -> None:
        self.agent = agent
        self.episodes = 0  # training episodes planned for
        self._loop = agent.loop(measure="on_demand")
        self._started = False
        self._features: Mapping[str, float] | None = None  # this step's, when rules need them

    @classmethod
    def for_dqn(
        cls,
        dqn: DQN,
        planner: Planner,
        *,
        cadence: Cadence = TRAINING_CADENCE,
        on_call: Callable[[PlannerCall], None] | None = None,
    ) -> PlanningStrategist:
        """A strategist for ``dqn``'s env and executor."""
        agent = HybridAgent(
            executor=dqn.executor,
            env_id=dqn.env_id,
            planner=planner,
            cadence=cadence,
            on_call=on_call,
        )
        return cls(agent)

    @property
    def planner_name(self) -> str:
        planner = self.agent.planner
        return planner.name if planner is not None else "none"

    def episode_start(
        self, env: gym.Env[Any, Any], obs: np.ndarray, info: Mapping[str, Any]
    ) -> None:
        self._loop.begin(info, env=env, obs=obs)
        self._started = True
        self.episodes += 1

    def before_step(self, env: gym.Env[Any, Any], obs: np.ndarray, step: int) -> Strategy | None:
        if not self._started:  # handed to learn mid-episode: plan from here on
            self._loop.begin({}, env=env, obs=obs, step=step)
            self._started = True
            self.episodes += 1
        else:
            self._loop.observe(obs)  # after_step had no observation to report
        planned = self._loop.before_step(step)
        self._features = planned.features
        return planned.strategy

    def step_features(self) -> Mapping[str, float] | None:
        return self._features

    def after_step(self, reward: float, info: Mapping[str, Any], action: int) -> None:
        # The loop records the game's own reward (info["raw_reward"]), as in recorded episodes.
        self._loop.after_step(action, reward, info)

    def close(self) -> None:
        """End the running episode's planning (records answers that arrived too late)."""
        self._loop.finish()
        self._started = False
