"""Executor.act applies a Strategy exactly as its docstring says: skill, bias, mask, epsilon."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from hybrid_agent.contracts import Strategy
from hybrid_agent.executor import Executor, QNetwork
from hybrid_agent.executor.executor import BIAS_FLOOR

NAMES = ["NOOP", "FIRE", "UP", "DOWN", "LEFT"]


class LinearQ(nn.Module):
    """Q = obs @ W: different observations give different, known Q-values."""

    def __init__(self, weight: np.ndarray) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.as_tensor(weight, dtype=torch.float32))
        self.obs_shape = (weight.shape[0],)
        self.n_actions = weight.shape[1]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.float() @ self.weight


def make_executor(seed: int = 0, beta: float = 1.0, **skills: nn.Module) -> Executor:
    rng = np.random.default_rng(123)
    networks = {"default": LinearQ(rng.standard_normal((3, len(NAMES)))), **skills}
    return Executor(networks=networks, action_names=NAMES, beta=beta, seed=seed)


def observations(n: int, seed: int = 7) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, 3)).astype(np.float32)


def test_no_strategy_is_plain_greedy() -> None:
    executor = make_executor()
    network = executor.networks["default"]
    assert isinstance(network, LinearQ)
    weight = network.weight.detach().numpy()
    for obs in observations(200):
        result = executor.act(obs)
        assert result.action == int(np.argmax(result.q_values))
        assert not result.explored and result.epsilon == 0.0 and result.skill == "default"
        # torch and numpy may sum the 3 float32 products in another order (FMA, AVX-512 kernels):
        # an absolute floor keeps a Q-value near 0 from failing on its last bit.
        np.testing.assert_allclose(result.q_values, obs @ weight, rtol=1e-5, atol=1e-6)


def test_explore_without_strategy_is_epsilon_greedy() -> None:
    executor = make_executor(seed=3)
    n, epsilon = 20_000, 0.3
    obs = observations(1)[0]
    results = [executor.act(obs, explore=epsilon) for _ in range(n)]
    greedy = int(np.argmax(results[0].q_values))
    explored = np.mean([r.explored for r in results])
    assert abs(explored - epsilon) < 0.02
    # A random draw lands on the greedy action 1/5 of the time.
    off_greedy = np.mean([r.action != greedy for r in results])
    assert abs(off_greedy - epsilon * 4 / 5) < 0.02
    assert all(r.action == greedy for r in results if not r.explored)


def test_epsilon_one_is_uniform_over_allowed_actions() -> None:
    executor = make_executor(seed=11)
    strategy = Strategy(allowed_actions=["FIRE", "DOWN", "LEFT"], epsilon=1.0)
    n = 9000
    actions = [executor.act(o, strategy).action for o in observations(n)]
    counts = np.bincount(actions, minlength=len(NAMES))
    assert counts[0] == counts[2] == 0  # NOOP and UP are masked
    allowed = counts[[1, 3, 4]]
    expected = n / 3
    chi_square = float(((allowed - expected) ** 2 / expected).sum())
    assert chi_square < 13.8  # p = 0.001 for 2 degrees of freedom


def test_mask_is_never_violated() -> None:
    executor = make_executor(seed=5)
    rng = np.random.default_rng(0)
    for obs in observations(400):
        allowed = sorted(rng.choice(NAMES, size=int(rng.integers(1, 5)), replace=False).tolist())
        bias = {name: float(rng.uniform(-1, 1)) for name in rng.choice(NAMES, size=3)}
        strategy = Strategy(
            allowed_actions=allowed, action_bias=bias, epsilon=float(rng.choice([0.0, 0.5, 1.0]))
        )
        result = executor.act(obs, strategy, explore=1.0)
        assert NAMES[result.action] in allowed
        actions, _ = executor.act_batch(np.stack([obs] * 8), strategy)
        assert {NAMES[a] for a in actions} <= set(allowed)


@pytest.mark.parametrize("beta", [0.5, 1.0, 2.0])
def test_bias_moves_the_argmax_exactly_as_the_formula_says(beta: float) -> None:
    executor = make_executor(beta=beta)
    bias_values = np.linspace(-1.0, 1.0, 21)
    moved = 0
    for obs in observations(20):
        q = executor.act(obs).q_values
        for target in range(len(NAMES)):
            for b in bias_values:
                strategy = Strategy(action_bias={NAMES[target]: float(b)})
                vector = np.zeros(len(NAMES), dtype=np.float32)
                vector[target] = b
                spread = np.float64(q.max()) - q.min() + BIAS_FLOOR * (1 + abs(float(q.max())))
                expected = int(np.argmax(q + beta * vector * spread))
                result = executor.act(obs, strategy)
                assert result.action == expected
                np.testing.assert_array_equal(result.q_values, q)  # raw Q is reported
                moved += expected != int(np.argmax(q))
    assert moved > 0  # the grid does move the argmax, so the check has teeth


def test_bias_and_mask_combine() -> None:
    executor = make_executor()
    obs = observations(1)[0]
    q = executor.act(obs).q_values
    worst = int(np.argmin(q))
    # The largest positive bias on the worst action, with it masked out: never chosen.
    strategy = Strategy(
        action_bias={NAMES[worst]: 1.0},
        allowed_actions=[n for i, n in enumerate(NAMES) if i != worst],
    )
    spread = np.float64(q.max()) - q.min() + BIAS_FLOOR * (1 + abs(float(q.max())))
    scores = q + 1.0 * np.eye(len(NAMES), dtype=np.float32)[worst] * spread
    scores[worst] = -np.inf
    assert executor.act(obs, strategy).action == int(np.argmax(scores))


def test_a_bias_of_one_wins_over_unbiased_actions_at_any_q_scale() -> None:
    for scale in (1e-4, 1.0, 1e4):
        executor = make_executor()
        with torch.no_grad():
            executor.networks["default"].weight.mul_(scale)  # Q = obs @ W scales with W
        for obs in observations(10):
            q = executor.act(obs).q_values
            worst = int(np.argmin(q))
            strategy = Strategy(action_bias={NAMES[worst]: 1.0})
            assert executor.act(obs, strategy).action == worst
            weak = Strategy(action_bias={NAMES[worst]: 0.01})  # only a tie-breaker
            if q.max() - q[worst] > 0.02 * (q.max() - q.min()):
                assert executor.act(obs, weak).action == int(np.argmax(q))


def test_strategy_epsilon_overrides_explore() -> None:
    executor = make_executor(seed=2)
    greedy = Strategy(epsilon=0.0)
    for obs in observations(300):
        result = executor.act(obs, greedy, explore=1.0)
        assert result.action == int(np.argmax(result.q_values)) and result.epsilon == 0.0


def test_skill_selects_the_network() -> None:
    q_fire = np.zeros((3, len(NAMES)), dtype=np.float32)
    q_fire[:, 1] = 1.0  # obs with positive sum -> FIRE
    executor = make_executor(fire=LinearQ(q_fire))
    assert executor.skills == ["default", "fire"]
    obs = np.ones(3, dtype=np.float32)
    result = executor.act(obs, Strategy(skill="fire"))
    assert result.skill == "fire" and result.action == 1
    np.testing.assert_allclose(result.q_values, obs @ q_fire)
    assert executor.act(obs, Strategy(skill=None)).skill == "default"
    np.testing.assert_allclose(executor.q_values(obs, skill="fire"), obs @ q_fire)


def test_unknown_names_are_errors_naming_the_field() -> None:
    executor = make_executor()
    obs = observations(1)[0]
    with pytest.raises(ValueError, match=r"strategy\.skill: unknown skill 'survive'"):
        executor.act(obs, Strategy(skill="survive"))
    with pytest.raises(ValueError, match=r"strategy\.action_bias: unknown action 'JUMP'"):
        executor.act(obs, Strategy(action_bias={"JUMP": 0.5}))
    with pytest.raises(ValueError, match=r"strategy\.allowed_actions: unknown action 'JUMP'"):
        executor.act(obs, Strategy(allowed_actions=["JUMP"]))
    with pytest.raises(ValueError, match=r"obs: expected shape \(3,\)"):
        executor.act(np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match="explore"):
        executor.act(obs, explore=1.5)


def test_add_skill_checks_the_action_count_and_replaces_cached_plans() -> None:
    executor = make_executor()
    with pytest.raises(ValueError, match="has 2 actions"):
        executor.add_skill("small", LinearQ(np.zeros((3, 2))))
    obs = np.ones(3, dtype=np.float32)
    strategy = Strategy(skill="fire")
    first = np.zeros((3, len(NAMES)), dtype=np.float32)
    first[:, 1] = 1.0
    executor.add_skill("fire", LinearQ(first))
    assert executor.act(obs, strategy).action == 1
    second = np.zeros((3, len(NAMES)), dtype=np.float32)
    second[:, 4] = 1.0
    executor.add_skill("fire", LinearQ(second))  # the same strategy object now uses the new net
    assert executor.act(obs, strategy).action == 4


def test_boltzmann_respects_mask_and_temperature() -> None:
    executor = make_executor(seed=4)
    obs = observations(1)[0]
    q = executor.act(obs).q_values
    cold = [executor.act(obs, temperature=1e-4).action for _ in range(200)]
    assert set(cold) == {int(np.argmax(q))}
    strategy = Strategy(allowed_actions=["UP", "DOWN"])
    hot = [executor.act(obs, strategy, temperature=1e4).action for _ in range(4000)]
    counts = np.bincount(hot, minlength=len(NAMES))
    assert counts[[0, 1, 4]].sum() == 0
    assert abs(counts[2] / 4000 - 0.5) < 0.04
    # A strategy epsilon turns Boltzmann off: epsilon-greedy with epsilon 0 = argmax.
    masked = q.copy()
    masked[[0, 1, 4]] = -np.inf
    pinned = Strategy(allowed_actions=["UP", "DOWN"], epsilon=0.0)
    assert executor.act(obs, pinned, temperature=1e4).action == int(np.argmax(masked))


def test_batch_matches_single_observations() -> None:
    executor = make_executor()
    batch = observations(64)
    strategy = Strategy(action_bias={"UP": 0.7}, allowed_actions=["UP", "DOWN", "NOOP"])
    actions, q = executor.act_batch(batch, strategy)
    single = [executor.act(obs, strategy) for obs in batch]
    assert actions.tolist() == [r.action for r in single]
    np.testing.assert_allclose(q, np.stack([r.q_values for r in single]), rtol=1e-5, atol=1e-6)


def test_same_seed_same_decisions() -> None:
    obs = observations(500)
    runs = [[make_executor(seed=9).act(o, explore=0.5).action for o in obs] for _ in range(2)]
    assert runs[0] == runs[1]


def test_uint8_frames_act_through_the_cnn() -> None:
    torch.manual_seed(0)
    cnn = QNetwork(
        obs_shape=(4, 84, 84),
        n_actions=len(NAMES),
        kind="nature_cnn",
        hidden_sizes=[512],
        dueling=True,
    )
    executor = Executor(networks={"default": cnn}, action_names=NAMES)
    frame = np.random.default_rng(0).integers(0, 256, size=(4, 84, 84), dtype=np.uint8)
    result = executor.act(frame, Strategy(allowed_actions=["LEFT", "UP"]))
    assert result.action in (2, 4) and result.q_values.dtype == np.float32
    with torch.inference_mode():
        expected = cnn(torch.from_numpy(frame).unsqueeze(0))[0].numpy()
    np.testing.assert_array_equal(result.q_values, expected)
