"""A planner's strategies during training episodes: :class:`PlanningStrategist`.

The DQN's training collection decides every step through the agent step
(:class:`~hybrid_agent.executor.step.AgentStep`), as
:meth:`HybridAgent.run_episode <hybrid_agent.agent.HybridAgent.run_episode>` and the service's
sessions do; a strategist is the plan attached to it (the executor's
:class:`~hybrid_agent.executor.strategist.Strategist` seam, a ``StepPlan``), and this one hands
each call to a :class:`~hybrid_agent.planning.PlanningLoop`: ``begin`` at every training episode,
then ``before_step`` / ``after_step`` around each env step. Steps are the episode's (as in
recorded episodes), so a call's ``requested_at_step`` / ``effective_step`` count from the
episode's start. Features are measured only when a request is due or the strategy's rules need
them (the describer may read the emulator's RAM).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from hybrid_agent.agent import HybridAgent
from hybrid_agent.contracts import Cadence, PlannedStep, Planner, PlannerCall
from hybrid_agent.executor.dqn import DQN

TRAINING_CADENCE = Cadence(mode="sync")  # reproducible: a job is a function of its spec


class PlanningStrategist:
    """Asks ``agent.planner`` for strategies while a DQN trains (a ``Strategist``: a
    ``StepPlan`` that names its planner).

    ``agent`` supplies the planner and its settings; its executor should be the training
    DQN's, so that the skills it reports are the ones acting. Call :meth:`close` when training
    is done: it records late answers and stops the async worker thread.
    """

    def __init__(self, agent: HybridAgent) -> None:
        self.agent = agent
        self.episodes = 0  # training episodes planned for (begun, late ones included)
        self._loop = agent.loop(measure="on_demand")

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

    # -- the StepPlan: each call goes to the planning loop ------------------------------------

    def begin(
        self,
        info: Mapping[str, Any] | None = None,
        *,
        env: Any = None,
        obs: Any = None,
        step: int = 0,
    ) -> None:
        self._loop.begin(info, env=env, obs=obs, step=step)
        self.episodes += 1

    def before_step(self, step: int | None = None) -> PlannedStep:
        return self._loop.before_step(step)

    def taken(self, action: int) -> None:
        self._loop.taken(action)

    def observe(
        self,
        obs: Any = None,
        *,
        reward: float | None = None,
        info: Mapping[str, Any] | None = None,
        features: Mapping[str, float] | None = None,
    ) -> None:
        self._loop.observe(obs, reward=reward, info=info, features=features)

    def after_step(
        self, action: int, reward: float, info: Mapping[str, Any], *, obs: Any = None
    ) -> float:
        # The loop records the game's own reward (info["raw_reward"]), as in recorded episodes.
        return self._loop.after_step(action, reward, info, obs=obs)

    def finish(self, *, wait: bool = True) -> None:
        self._loop.finish(wait=wait)

    def close(self) -> None:
        """End the running episode's planning (records answers that arrived too late)."""
        self._loop.finish()
