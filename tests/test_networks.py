"""Q-networks: shapes, dueling identity, in-network uint8 scaling, speed options keep results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybrid_agent.executor import QNetwork, build_q_network, get_preset


def frames(batch: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.integers(0, 256, size=(batch, 4, 84, 84), dtype=np.uint8))


def test_mlp_shapes_and_layers() -> None:
    net = QNetwork(obs_shape=(4,), n_actions=2, kind="mlp", hidden_sizes=[64, 32])
    q = net(torch.zeros(5, 4))
    assert q.shape == (5, 2) and q.dtype == torch.float32
    widths = [m.out_features for m in net.body if isinstance(m, torch.nn.Linear)]
    assert widths == [64, 32] and net.value is None


def test_nature_cnn_matches_the_seed_architecture() -> None:
    net = build_q_network(get_preset("videopinball"), (4, 84, 84), 9, speed=False)
    convs = [m for m in net.torso if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (32, (8, 8), (4, 4)),
        (64, (4, 4), (2, 2)),
        (64, (3, 3), (1, 1)),
    ]
    first = net.body[0]
    assert isinstance(first, torch.nn.Linear)
    assert (first.in_features, first.out_features) == (3136, 512)
    assert net.value is not None and net.value.out_features == 1
    assert net(frames(3)).shape == (3, 9)


def test_dueling_q_is_value_plus_centred_advantage() -> None:
    torch.manual_seed(0)
    net = QNetwork(obs_shape=(6,), n_actions=4, hidden_sizes=[16], dueling=True)
    obs = torch.randn(10, 6)
    q = net(obs)
    hidden = net.body(net.torso(obs))
    assert net.value is not None
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), net.value(hidden))
    advantage = net.advantage(hidden)
    torch.testing.assert_close(q - q.mean(dim=1, keepdim=True), advantage - advantage.mean(1, True))


def test_uint8_frames_are_scaled_inside_the_network() -> None:
    torch.manual_seed(1)
    net = QNetwork(obs_shape=(4, 84, 84), n_actions=9, kind="nature_cnn", hidden_sizes=[512])
    x = frames(2)
    torch.testing.assert_close(net(x), net(x.float() / 255.0))


def test_bf16_and_channels_last_keep_the_q_values() -> None:
    torch.manual_seed(2)
    plain = QNetwork(obs_shape=(4, 84, 84), n_actions=9, kind="nature_cnn", hidden_sizes=[512])
    fast = QNetwork(
        obs_shape=(4, 84, 84),
        n_actions=9,
        kind="nature_cnn",
        hidden_sizes=[512],
        bf16=True,
        channels_last=True,
    )
    fast.load_state_dict(plain.state_dict())
    x = frames(8, seed=3)
    with torch.no_grad():
        reference, q = plain(x), fast(x)
    assert q.dtype == torch.float32
    # bf16 convolutions: Q within a few percent of the Q spread, argmax mostly unchanged.
    spread = float(reference.std())
    assert float((q - reference).abs().max()) < 0.1 * spread
    cl = QNetwork(
        obs_shape=(4, 84, 84),
        n_actions=9,
        kind="nature_cnn",
        hidden_sizes=[512],
        channels_last=True,
    )
    cl.load_state_dict(plain.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(cl(x), reference, rtol=1e-4, atol=1e-5)


def test_gradients_flow_through_bf16_torso() -> None:
    torch.manual_seed(3)
    net = QNetwork(
        obs_shape=(4, 84, 84), n_actions=9, kind="nature_cnn", hidden_sizes=[512], bf16=True
    )
    net(frames(4)).sum().backward()
    grads = [p.grad for p in net.parameters()]
    assert all(
        g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads
    )
    first = net.torso[0]
    assert isinstance(first, torch.nn.Conv2d) and first.weight.grad is not None
    assert float(first.weight.grad.abs().sum()) > 0


def test_cnn_needs_image_observations() -> None:
    with pytest.raises(ValueError, match="nature_cnn"):
        QNetwork(obs_shape=(4,), n_actions=2, kind="nature_cnn")
