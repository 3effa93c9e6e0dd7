"""Stepping sessions without HTTP: ``hybrid_agent.serving.SessionManager`` driven directly
(client-side and server-side envs, planner history, lives and features)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from hybrid_agent.config import Settings
from hybrid_agent.contracts import PlannerCall, PlannerOptions
from hybrid_agent.executor import build_q_network, get_preset
from hybrid_agent.serving import MAX_HISTORY, ActInput, ResolvedModel, SessionManager

OBS = np.zeros(4, dtype=np.float32)
SYNC_EVERY_STEP = PlannerOptions(kind="rules", mode="sync", every_n=1)


def cartpole_model() -> ResolvedModel:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        network = build_q_network(get_preset("cartpole"), (4,), 2).eval()
    return ResolvedModel(
        name=None,
        env_id="CartPole-v1",
        networks={"default": network},
        action_names=["LEFT", "RIGHT"],
        obs_shape=(4,),
        obs_dtype=np.dtype(np.float32),
        untrained=True,
    )


@pytest.fixture
def sessions(settings: Settings) -> Iterator[SessionManager]:
    manager = SessionManager(settings=settings)
    yield manager
    manager.close_all()


def test_session_planning_history_stays_bounded(sessions: SessionManager) -> None:
    calls: list[PlannerCall] = []
    session = sessions.open(
        model=cartpole_model(),
        options=SYNC_EVERY_STEP,
        client_env=True,
        seed=0,
        explore=None,
        on_call=calls.append,
    )
    for _ in range(3 * MAX_HISTORY):
        session.act(ActInput(OBS))
    assert len(calls) == 3 * MAX_HISTORY  # asked at every step
    assert len(session.loop.calls) <= 2 * MAX_HISTORY
    assert len(session.loop.strategies) <= 2 * MAX_HISTORY
    assert session.loop.calls[-1] == calls[-1]  # the newest are the ones kept


def test_client_lives_and_rewards_reach_the_planner(sessions: SessionManager) -> None:
    calls: list[PlannerCall] = []
    session = sessions.open(
        model=cartpole_model(),
        options=PlannerOptions(kind="rules", mode="sync", every_n=100),
        client_env=True,
        seed=0,
        explore=None,
        on_call=calls.append,
    )
    session.act(ActInput(OBS, lives=3))
    session.act(ActInput(OBS, reward=1.0, lives=3))
    assert [c.requested_at_step for c in calls] == [0]
    session.act(ActInput(OBS, reward=2.0, lives=2))  # a life lost: asked again at once
    assert [c.requested_at_step for c in calls] == [0, 2]
    assert session.episode_return == 3.0 and session.step_count == 3
    session.act(ActInput(OBS, episode_start=True))  # a new episode starts over
    assert session.step_count == 1 and session.episode_return == 0.0
    assert [c.requested_at_step for c in calls] == [0, 2, 0]


def test_unknown_client_features_change_nothing(sessions: SessionManager) -> None:
    session = sessions.open(
        model=cartpole_model(), options=None, client_env=True, seed=0, explore=None
    )
    session.act(ActInput(OBS))
    with pytest.raises(ValueError, match="ball_z"):
        session.act(ActInput(OBS, episode_start=True, features={"ball_z": 1.0}))
    assert session.step_count == 1  # the refused act did not start a new episode


def test_server_env_session_plays_the_env_with_its_planner(sessions: SessionManager) -> None:
    session = sessions.open(
        model=cartpole_model(), options=SYNC_EVERY_STEP, client_env=False, seed=3, explore=None
    )
    outcomes = [session.step() for _ in range(5)]
    assert [o.decision.step for o in outcomes] == list(range(5))
    assert all(o.decision.strategy_source == "rules" for o in outcomes)
    assert session.episode_return == sum(o.reward for o in outcomes) == 5.0
    forced = session.step(action=1)
    assert forced.action == 1
    assert session.agent.cadence.mode == "sync" and session.planner_kind == "rules"
    assert not session.waits_on_io
