"""The DQN update and training loop: targets, optimizer, target sync, schedules, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hybrid_agent.envs import EnvSpec
from hybrid_agent.executor import DQN, ReplaySample, TrainProgress, build_q_network, load_config
from hybrid_agent.executor.exploration import Exploration, LinearSchedule
from hybrid_agent.executor.update import DQNUpdate, FusedRMSprop


class LinearQ(nn.Module):
    def __init__(self, seed: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.linear = nn.Linear(3, 4)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.linear(obs)


def batch(seed: int = 0, n: int = 16) -> ReplaySample:
    rng = np.random.default_rng(seed)
    discounts = np.full(n, 0.99**3, dtype=np.float32)
    discounts[::4] = 0.0  # some windows end in a termination
    return ReplaySample(
        obs=rng.standard_normal((n, 3)).astype(np.float32),
        actions=rng.integers(0, 4, n),
        returns=rng.standard_normal(n).astype(np.float32),
        next_obs=rng.standard_normal((n, 3)).astype(np.float32),
        discounts=discounts,
        indices=np.arange(n),
    )


def make_update(**overrides: object) -> DQNUpdate:
    config = load_config({"preset": "cartpole", "max_grad_norm": None, **overrides})
    online, target = LinearQ(0), LinearQ(1)
    result = DQNUpdate(config=config, online=online, target=target)
    # DQNUpdate starts the target as a copy; give it different weights to tell them apart.
    with torch.no_grad():
        for p in target.parameters():
            p.add_(0.5)
    return result


@pytest.mark.parametrize("double", [True, False])
@pytest.mark.parametrize("loss", ["huber", "mse"])
def test_update_regresses_onto_the_n_step_target(double: bool, loss: str) -> None:
    upd = make_update(double_dqn=double, loss=loss)
    b = batch()
    obs, next_obs = torch.from_numpy(b.obs), torch.from_numpy(b.next_obs)
    with torch.no_grad():
        q_target_next = upd.target(next_obs)
        chooser = upd.online(next_obs) if double else q_target_next
        best = chooser.argmax(1)
        y = (
            torch.from_numpy(b.returns)
            + torch.from_numpy(b.discounts) * q_target_next[torch.arange(16), best]
        )
        q = upd.online(obs)[torch.arange(16), torch.from_numpy(b.actions)]
        expected = F.smooth_l1_loss(q, y) if loss == "huber" else F.mse_loss(q, y)
    before = [p.detach().clone() for p in upd.online.parameters()]
    got_loss, q_mean, grad_norm = upd.step(b)
    assert got_loss == pytest.approx(float(expected), rel=1e-6)
    assert q_mean == pytest.approx(float(q.mean()), rel=1e-6)
    assert grad_norm > 0 and upd.n_updates == 1
    assert any(not torch.equal(a, p) for a, p in zip(before, upd.online.parameters(), strict=True))


def test_terminated_windows_do_not_bootstrap() -> None:
    upd = make_update()
    b = batch()
    zero = ReplaySample(
        obs=b.obs,
        actions=b.actions,
        returns=b.returns,
        next_obs=b.next_obs * 1000.0,  # would blow up the target if it were used
        discounts=np.zeros(16, dtype=np.float32),
        indices=b.indices,
    )
    with torch.no_grad():
        q = upd.online(torch.from_numpy(b.obs))[torch.arange(16), torch.from_numpy(b.actions)]
        expected = F.smooth_l1_loss(q, torch.from_numpy(b.returns))
    assert upd.step(zero)[0] == pytest.approx(float(expected), rel=1e-6)


def test_gradient_clipping_bounds_the_step() -> None:
    upd = make_update(max_grad_norm=1e-3, loss="mse", optimizer="rmsprop")
    b = batch()
    _, _, norm = upd.step(b)
    assert norm > 1e-3  # the raw norm is reported; the applied gradient was scaled to 1e-3
    grads = [p.grad for p in upd.params if p.grad is not None]
    assert float(nn.utils.get_total_norm(grads)) == pytest.approx(1e-3, rel=1e-3)


def test_fused_rmsprop_is_torch_rmsprop() -> None:
    torch.manual_seed(0)
    a = [nn.Parameter(torch.randn(40, 30)), nn.Parameter(torch.randn(30))]
    b = [nn.Parameter(p.detach().clone()) for p in a]
    reference = torch.optim.RMSprop(a, lr=2.5e-4, alpha=0.95, eps=1e-5)
    fused = FusedRMSprop(b, lr=2.5e-4, alpha=0.95, eps=1e-5)
    for step in range(200):
        for p, q in zip(a, b, strict=True):
            g = torch.randn_like(p) * (0.01 + step / 50)
            p.grad, q.grad = g.clone(), g.clone()
        reference.step()
        fused.step()
    for p, q in zip(a, b, strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_target_update_hard_and_polyak() -> None:
    upd = make_update()
    upd.update_target()
    for t, o in zip(upd.target.parameters(), upd.online.parameters(), strict=True):
        assert torch.equal(t, o)
    soft = make_update(tau=0.25)
    expected = [
        0.25 * o.detach() + 0.75 * t.detach()
        for t, o in zip(soft.target.parameters(), soft.online.parameters(), strict=True)
    ]
    soft.update_target()
    for t, e in zip(soft.target.parameters(), expected, strict=True):
        torch.testing.assert_close(t, e)


def test_schedules() -> None:
    linear = LinearSchedule(1.0, 0.1, 100)
    assert [linear(s) for s in (0, 50, 100, 1000)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    floored = Exploration("epsilon", linear, floor=0.3)
    assert floored.epsilon(100) == 0.3 and floored.epsilon(0) == 1.0
    assert floored.temperature(0) is None
    boltzmann = Exploration("boltzmann", LinearSchedule(2.0, 0.5, 10))
    assert boltzmann.temperature(5) == pytest.approx(1.25) and boltzmann.epsilon(5) == 0.0


# --------------------------------------------------------------------------- the loop

TINY = {
    "preset": "cartpole",
    "hidden_sizes": [16],
    "learning_starts": 64,
    "train_freq": 8,
    "gradient_steps": 2,
    "batch_size": 16,
    "buffer_size": 1000,
    "target_update_interval": 32,
    "exploration_steps": 200,
    "eval_every": 0,
    "log_every": 100,
}


def tiny(seed: int = 1, **overrides: object) -> DQN:
    return DQN(config=load_config({**TINY, **overrides}), env=EnvSpec("CartPole-v1"), seed=seed)


def params(dqn: DQN) -> list[torch.Tensor]:
    return [p.detach().clone() for p in dqn.q_net.parameters()]


def test_training_is_a_function_of_config_and_seed() -> None:
    a, b = tiny(), tiny()
    a.learn(400)
    b.learn(400)
    for x, y in zip(params(a), params(b), strict=True):
        assert torch.equal(x, y)
    c = tiny(seed=2)
    c.learn(400)
    assert any(not torch.equal(x, y) for x, y in zip(params(a), params(c), strict=True))


def test_evaluating_does_not_change_the_run() -> None:
    plain, evaluated = tiny(), tiny(eval_every=100, eval_episodes=3)
    plain.learn(400)
    evaluated.learn(400)
    assert evaluated.last_eval_returns is not None and len(evaluated.last_eval_returns) == 3
    for x, y in zip(params(plain), params(evaluated), strict=True):
        assert torch.equal(x, y)


def test_learn_continues_counters_and_callbacks_can_stop() -> None:
    whole, split = tiny(), tiny()
    whole.learn(400)
    split.learn(250).learn(150)
    assert split.num_timesteps == 400
    for x, y in zip(params(whole), params(split), strict=True):
        assert torch.equal(x, y)
    expected_updates = (400 - 64) // 8 * 2
    assert whole.update.n_updates == expected_updates
    seen: list[TrainProgress] = []
    stopper = tiny()

    def record(progress: TrainProgress) -> bool:
        seen.append(progress)
        return progress.step < 123

    stopper.learn(400, callback=record)
    assert stopper.num_timesteps == 123 and [p.step for p in seen] == list(range(1, 124))
    assert seen[-1].epsilon == pytest.approx(1.0 - 0.96 * 122 / 200)


def test_target_follows_online_at_sync_points() -> None:
    synced = tiny(target_update_interval=8)  # every round
    synced.learn(200)
    lagging = tiny(target_update_interval=10_000)  # never within the run
    lagging.learn(200)
    target, online = synced.update.target.state_dict(), synced.q_net.state_dict()
    assert all(torch.equal(target[k], online[k]) for k in target)
    target, online = lagging.update.target.state_dict(), lagging.q_net.state_dict()
    assert not all(torch.equal(target[k], online[k]) for k in target)


def test_set_stage_switches_env_and_applies_an_epsilon_floor() -> None:
    dqn = tiny()
    dqn.learn(100)
    stored = len(dqn.replay)
    dqn.set_stage(EnvSpec("CartPole-v1", {"max_episode_steps": 20}), epsilon=0.5)
    progress: list[TrainProgress] = []
    dqn.learn(300, callback=progress.append)
    assert len(dqn.replay) == stored + 300  # the replay was kept
    assert min(p.epsilon for p in progress) == 0.5
    assert all(length <= 20 for _, _, length in list(dqn.collector.recent)[-5:])
    with pytest.raises(ValueError, match="surprise"):
        dqn.set_stage(EnvSpec("CartPole-v1", {"surprise": 1}))
    with pytest.raises(ValueError, match="env_id"):
        dqn.set_stage(EnvSpec("MountainCar-v0"))
    assert dqn.env_overrides == {"max_episode_steps": 20}  # a bad stage changes nothing
    dqn.set_stage()  # back to the base: no overrides, no floor
    assert dqn.env_overrides == {} and dqn.epsilon_floor is None


def test_boltzmann_exploration_trains() -> None:
    dqn = tiny(exploration="boltzmann", boltzmann_initial_tau=5.0, boltzmann_final_tau=0.1)
    progress: list[TrainProgress] = []
    dqn.learn(200, callback=progress.append)
    assert dqn.update.n_updates > 0 and progress[-1].epsilon == 0.0
    assert dqn.episodes > 0


def test_mixed_precision_update_agrees_with_float32() -> None:
    """bf16 convolutions and hidden layer (heads fp32): same loss and gradient direction."""
    config = load_config({"preset": "videopinball"})
    rng = np.random.default_rng(0)
    frames = ReplaySample(
        obs=rng.integers(0, 256, (32, 4, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 9, 32),
        returns=(rng.standard_normal(32) * 500).astype(np.float32),  # pinball-sized rewards
        next_obs=rng.integers(0, 256, (32, 4, 84, 84), dtype=np.uint8),
        discounts=np.full(32, 0.99, dtype=np.float32),
        indices=np.arange(32),
    )
    grads = []
    losses = []
    for bf16 in (False, True):
        torch.manual_seed(0)
        cfg = load_config(config, bf16=bf16, channels_last=bf16, max_grad_norm=None)
        upd = DQNUpdate(
            config=cfg,
            online=build_q_network(cfg, (4, 84, 84), 9),
            target=build_q_network(cfg, (4, 84, 84), 9),
        )
        assert upd.mixed_precision == bf16
        losses.append(upd.step(frames)[0])  # p.grad still holds this update's gradient
        grads.append(torch.cat([p.grad.flatten() for p in upd.params if p.grad is not None]))
    assert losses[1] == pytest.approx(losses[0], rel=1e-2)
    cosine = F.cosine_similarity(grads[0], grads[1], dim=0)
    assert float(cosine) > 0.99
