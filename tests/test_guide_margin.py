"""Distilling the planner's rules into the executor: the rule's choice labels the state
(`ActResult.guide`), the replay keeps the label, and the update's large-margin loss
(DQNConfig.guide_margin, DQfD) pulls the executor's own ranking towards it."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from hybrid_agent.contracts import (
    Cadence,
    Condition,
    Planned,
    PlanningContext,
    Strategy,
    StrategyRule,
)
from hybrid_agent.envs import EnvSpec
from hybrid_agent.executor import DQN, DQNConfig, Executor, load_config
from hybrid_agent.executor.checkpoint import read_meta
from hybrid_agent.executor.networks import build_q_network
from hybrid_agent.executor.replay import ReplayBuffer
from hybrid_agent.executor.update import DQNUpdate, guide_margin_loss
from hybrid_agent.planner import RulesPlanner
from hybrid_agent.training.strategist import PlanningStrategist

NAMES = ["NOOP", "LEFT", "RIGHT"]


class FixedQ(nn.Module):
    obs_shape = (2,)
    n_actions = 3

    def forward(self, obs: torch.Tensor) -> torch.Tensor:  # NOOP best, RIGHT worst
        return torch.tensor([[3.0, 2.0, 1.0]]).expand(obs.shape[0], -1)


def lean_right() -> Strategy:
    rule = StrategyRule(
        when=[Condition(feature="x", op=">", value=0.0)], action_bias={"RIGHT": 1.0}
    )
    return Strategy(rules=[rule])


# --------------------------------------------------------------------------- the label


def test_the_guide_is_the_rules_greedy_choice_even_on_a_random_step() -> None:
    ex = Executor(networks={"default": FixedQ()}, action_names=NAMES, seed=0)
    obs = np.zeros(2, np.float32)
    held = [ex.act(obs, lean_right(), explore=0.5, features={"x": 1.0}) for _ in range(200)]
    assert {r.guide for r in held} == {NAMES.index("RIGHT")}
    assert any(r.explored and r.action != r.guide for r in held)  # the label is not the action
    # No rule holds (or no strategy at all): no label, even though the strategy steered.
    assert ex.act(obs, lean_right(), features={"x": -1.0}).guide == -1
    assert ex.act(obs, Strategy(action_bias={"LEFT": 1.0})).guide == -1
    assert ex.act(obs).guide == -1


# --------------------------------------------------------------------------- the loss


def test_margin_loss_is_zero_once_the_guide_leads_by_the_margin() -> None:
    q = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, 2.0, 0.0], [9.0, 9.0, 9.0]])
    guides = torch.tensor([0, 0, 0, -1])
    # Row 0 leads by 1 >= 0.8: 0; row 1 leads by 0.5: 0.3; row 2 trails by 2: 2.8; row 3 has
    # no label and does not count in the mean.
    loss = guide_margin_loss(q, guides, 0.8)
    assert loss is not None
    assert float(loss) == pytest.approx((0.0 + 0.3 + 2.8) / 3)
    assert guide_margin_loss(q, torch.full((4,), -1), 0.8) is None


def _update(**fields: object) -> DQNUpdate:
    config = DQNConfig(network="mlp", hidden_sizes=[8], batch_size=4, buffer_size=16, **fields)
    torch.manual_seed(0)
    return DQNUpdate(
        config=config,
        online=build_q_network(config, (3,), 3),
        target=build_q_network(config, (3,), 3),
    )


def _filled_replay(guide: int) -> ReplayBuffer:
    replay = ReplayBuffer(capacity=16, obs_shape=(3,), seed=0)
    rng = np.random.default_rng(0)
    for i in range(12):
        obs = rng.normal(size=3).astype(np.float32)
        replay.add(obs, i % 3, 1.0, obs + 1, i % 4 == 3, False, guide=guide)
    return replay


def test_updates_with_guides_move_q_towards_the_guided_action() -> None:
    guided = _update(guide_margin=0.8, learning_rate=3e-3)
    plain = _update(learning_rate=3e-3)
    replay = _filled_replay(guide=2)
    obs = torch.from_numpy(replay.sample(8).obs)
    for _ in range(300):
        batch = replay.sample(4)
        guided.step(batch)
        plain.step(batch)
    with torch.no_grad():
        lead = lambda net: net(obs)[:, 2] - net(obs)[:, :2].max(dim=1).values  # noqa: E731
        assert bool((lead(guided.online) > 0.5).all())
        assert not bool((lead(plain.online) > 0.5).all())


def test_unlabelled_batches_and_a_zero_margin_leave_the_update_unchanged() -> None:
    a, b = _update(guide_margin=0.8), _update()
    labelled = _filled_replay(guide=1).sample(4)
    for batch in (_filled_replay(guide=-1).sample(4), _filled_replay(guide=-1).sample(4)):
        assert a.step(batch) == b.step(batch)
    c = _update(guide_margin=0.0)
    assert c.step(labelled) == _update().step(labelled)


# --------------------------------------------------------------------------- the replay


def test_the_replay_keeps_each_transitions_guide_through_save_and_load(tmp_path: Path) -> None:
    replay = ReplayBuffer(capacity=8, obs_shape=(1,), seed=0)
    for i in range(11):  # wraps around
        replay.add(
            np.array([i], np.float32),
            0,
            0.0,
            np.array([i + 1], np.float32),
            False,
            False,
            guide=i % 3 - 1,
        )
    sample = replay.sample(64)
    assert sample.guides is not None
    np.testing.assert_array_equal(sample.guides, sample.obs[:, 0].astype(np.int64) % 3 - 1)
    replay.save(tmp_path / "r.npz")
    loaded = ReplayBuffer.load(tmp_path / "r.npz")
    again = loaded.sample(64)
    assert again.guides is not None
    np.testing.assert_array_equal(again.guides, again.obs[:, 0].astype(np.int64) % 3 - 1)
    with pytest.raises(ValueError, match="guide"):
        replay.add(np.zeros(1, np.float32), 0, 0.0, np.zeros(1, np.float32), False, False, guide=-2)


def test_a_replay_file_from_before_guides_loads_unlabelled(tmp_path: Path) -> None:
    replay = _filled_replay(guide=2)
    replay.save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != "guides"}
    np.savez(tmp_path / "old.npz", **arrays)
    sample = ReplayBuffer.load(tmp_path / "old.npz").sample(16)
    assert sample.guides is not None and bool((sample.guides == -1).all())


# --------------------------------------------------------------------------- training


class PushRightWhenLeaning(RulesPlanner):
    """A rule on a CartPole feature: push right while the pole leans right."""

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        call = super().strategy(ctx).call
        rule = StrategyRule(
            when=[Condition(feature="pole_angle", op=">", value=0.0)], action_bias={"RIGHT": 1.0}
        )
        return Planned(Strategy(rules=[rule], horizon=1_000), call)


def test_training_with_rules_stores_their_choice_for_the_states_they_held() -> None:
    config = load_config(
        {"preset": "cartpole", "learning_starts": 50, "buffer_size": 1_000, "guide_margin": 0.8}
    )
    dqn = DQN(config=config, env=EnvSpec("CartPole-v1"), seed=0)
    strategist = PlanningStrategist.for_dqn(
        dqn, PushRightWhenLeaning(), cadence=Cadence(every_n=50, mode="sync")
    )
    try:
        dqn.learn(300, strategist=strategist)
    finally:
        strategist.close()
        dqn.close()
    sample = dqn.replay.sample(512)
    assert sample.guides is not None
    leaning = sample.obs[:, 2] > 0.0
    right = dqn.action_names.index("RIGHT")
    np.testing.assert_array_equal(sample.guides[leaning], right)
    np.testing.assert_array_equal(sample.guides[~leaning], -1)
    assert dqn.update.n_updates > 0


class RecordingPush(PushRightWhenLeaning):
    """Also keeps what each strategy request was told about the executor."""

    def __init__(self) -> None:
        self.told: list[str | None] = []

    def strategy(self, ctx: PlanningContext) -> Planned[Strategy]:
        self.told.append(ctx.executor_guided_by)
        return super().strategy(ctx)


def _learn_under(dqn: DQN, planner: RulesPlanner, steps: int) -> None:
    strategist = PlanningStrategist.for_dqn(dqn, planner, cadence=Cadence(every_n=50, mode="sync"))
    try:
        dqn.learn(steps, strategist=strategist)
    finally:
        strategist.close()


@pytest.mark.parametrize(("margin", "recorded"), [(0.8, "rules"), (0.0, None)])
def test_a_checkpoint_names_the_planner_whose_rules_its_guide_margin_taught(
    tmp_path: Path, margin: float, recorded: str | None
) -> None:
    config = load_config(
        {"preset": "cartpole", "learning_starts": 50, "buffer_size": 1_000, "guide_margin": margin}
    )
    dqn = DQN(config=config, env=EnvSpec("CartPole-v1"), seed=0)
    _learn_under(dqn, PushRightWhenLeaning(), 120)
    dqn.save(tmp_path / "ckpt", include_state=True)
    dqn.close()
    assert read_meta(tmp_path / "ckpt").guided_by == recorded
    resumed = DQN.load(tmp_path / "ckpt", resume=True)
    assert resumed.guided_by == recorded
    # Training on under the rules: the planner is never told the executor knows them, or the
    # rules would stop teaching (a tie-breaker's label is mostly the executor's own choice).
    planner = RecordingPush()
    _learn_under(resumed, planner, 120)
    resumed.close()
    assert planner.told and set(planner.told) == {None}


def test_training_says_when_its_guide_margin_can_do_nothing() -> None:
    config = load_config({"preset": "cartpole", "learning_starts": 50, "guide_margin": 0.8})
    dqn = DQN(config=config, env=EnvSpec("CartPole-v1"), seed=0)
    with pytest.warns(UserWarning, match="no strategist") as caught:
        dqn.learn(5)
    assert "guide_margin=0.8" in str(caught[0].message)
    with warnings.catch_warnings():  # with strategies, the margin has rules to learn from
        warnings.simplefilter("error")
        _learn_under(dqn, PushRightWhenLeaning(), 5)
    dqn.close()
