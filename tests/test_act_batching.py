"""ActBatcher: each request gets exactly the ActResult its own Executor.act would give, whatever
the batch it rode in; one request's error fails only it; bounded queue; clean close.

Batch composition is only asserted under `ActBatcher.hold()` (requests queue while the worker
waits), never from timing. Timeouts on futures are a safety net against hangs, not assertions.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch
from batched_acts import submit_act
from pydantic import ValidationError
from torch import nn

from hybrid_agent.config import Settings
from hybrid_agent.contracts import Condition, Strategy, StrategyRule
from hybrid_agent.executor import ActResult, Executor, build_q_network, get_preset
from hybrid_agent.serving.batching import (
    MAX_ALONE_S,
    MAX_BATCH_LIMIT,
    MAX_WINDOW_S,
    ActBatcher,
    BatcherClosedError,
    QueueFullError,
    Returners,
)

WAIT = 60.0  # seconds: only so that a bug fails the test instead of hanging it
PINBALL = ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPFIRE", "RIGHTFIRE", "LEFTFIRE"]
CARTPOLE = ["LEFT", "RIGHT"]


@dataclass(frozen=True)
class Call:
    """One act request: Executor.act's arguments."""

    obs: np.ndarray
    strategy: Strategy | None = None
    explore: float | None = None
    temperature: float | None = None
    features: dict[str, float] | None = None


class Recording(nn.Module):
    """Q = obs @ W (float), recording every forward's batch size and thread."""

    def __init__(self, weight: np.ndarray) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.as_tensor(weight, dtype=torch.float32))
        self.obs_shape = (weight.shape[0],)
        self.n_actions = weight.shape[1]
        self.calls: list[tuple[int, str]] = []

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self.calls.append((obs.shape[0], threading.current_thread().name))
        return obs.float() @ self.weight

    @property
    def sizes(self) -> list[int]:
        return [size for size, _ in self.calls]


class AnyLength(nn.Module):
    """No `obs_shape`: takes observations of any length (Q = [sum, -sum, 0])."""

    n_actions = 3

    def __init__(self) -> None:
        super().__init__()
        self.sizes: list[int] = []

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self.sizes.append(obs.shape[0])
        total = obs.float().sum(dim=1)
        return torch.stack([total, -total, torch.zeros_like(total)], dim=1)


def identity(n: int = 8) -> Recording:
    """Q = obs exactly (a matmul by the identity adds only zeros): the greedy action of an
    observation is its argmax, and its Q-values tell whose request a row answered."""
    return Recording(np.eye(n, dtype=np.float32))


def names(n: int) -> list[str]:
    return [f"A{i}" for i in range(n)]


def pinball_cnn() -> nn.Module:
    torch.manual_seed(0)
    return build_q_network(get_preset("videopinball"), (4, 84, 84), len(PINBALL)).eval()


def cartpole_mlp() -> nn.Module:
    torch.manual_seed(0)
    return build_q_network(get_preset("cartpole"), (4,), len(CARTPOLE)).eval()


def frames(rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, 256, size=(4, 84, 84), dtype=np.uint8)


def states(rng: np.random.Generator) -> np.ndarray:
    return rng.standard_normal(4).astype(np.float32)


CASES: dict[str, tuple[Callable[[], nn.Module], list[str], Callable[..., np.ndarray]]] = {
    "cartpole_mlp": (cartpole_mlp, CARTPOLE, states),
    "videopinball_cnn": (pinball_cnn, PINBALL, frames),
}


def strategies(actions: Sequence[str]) -> list[Strategy | None]:
    """No strategy, a bias, a mask, and rules on a feature `x` (rule 0: bias; rule 1: mask)."""
    rule_bias = StrategyRule(
        when=[Condition(feature="x", op=">", value=0.0)], action_bias={actions[-1]: 0.8}
    )
    rule_mask = StrategyRule(
        when=[Condition(feature="x", op="<", value=-0.5)], allowed_actions=[actions[0]]
    )
    return [
        None,
        Strategy(action_bias={actions[0]: 0.4, actions[-1]: -0.3}),
        Strategy(allowed_actions=list(actions[1:])),
        Strategy(action_bias={actions[0]: 0.2}, rules=[rule_bias, rule_mask]),
    ]


def calls_for(
    actions: Sequence[str], make_obs: Callable[..., np.ndarray], n: int, **kwargs: Any
) -> list[Call]:
    rng = np.random.default_rng(1)
    plans = strategies(actions)
    feature_values = [None, {"x": 1.0}, {"x": -1.0}, {"x": 0.0}, {"x": float("nan")}]
    return [
        Call(
            make_obs(rng),
            plans[i % len(plans)],
            features=feature_values[i % len(feature_values)],
            **kwargs,
        )
        for i in range(n)
    ]


def act(executor: Executor, call: Call) -> ActResult:
    return executor.act(
        call.obs,
        call.strategy,
        call.explore,
        temperature=call.temperature,
        features=call.features,
    )


def submit(batcher: ActBatcher, executor: Executor, call: Call) -> Future[ActResult]:
    return submit_act(
        batcher,
        executor,
        call.obs,
        call.strategy,
        call.explore,
        temperature=call.temperature,
        features=call.features,
    )


def assert_same(got: ActResult, want: ActResult) -> None:
    """Equal decisions; Q-values equal up to the rounding of a batched matmul."""
    assert (got.action, got.skill, got.epsilon, got.explored, got.guide) == (
        want.action,
        want.skill,
        want.epsilon,
        want.explored,
        want.guide,
    )
    np.testing.assert_allclose(got.q_values, want.q_values, rtol=1e-5, atol=1e-6)


# -- the batched result is Executor.act's -------------------------------------------------------


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_greedy_batch_gives_each_request_its_own_act_result(case: str) -> None:
    build, actions, make_obs = CASES[case]
    network = build()
    calls = calls_for(actions, make_obs, 20)
    reference = Executor(networks={"default": network}, action_names=actions)
    want = [act(reference, call) for call in calls]
    sizes: list[int] = []
    with ActBatcher(max_batch=64, on_batch=lambda size, _: sizes.append(size)) as batcher:
        with batcher.hold():  # one executor per caller, as sessions have
            futures = [
                submit(batcher, Executor(networks={"default": network}, action_names=actions), c)
                for c in calls
            ]
        got = [f.result(WAIT) for f in futures]
    assert sizes == [len(calls)]  # all rode in one forward
    for g, w in zip(got, want, strict=True):
        assert_same(g, w)
    assert {w.guide for w in want} != {-1} and len({w.action for w in want}) > 1  # has teeth


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("max_batch", [1, 7, 64])
def test_exploration_draws_are_each_executors_own_whatever_the_grouping(
    case: str, max_batch: int
) -> None:
    build, actions, make_obs = CASES[case]
    network = build()
    n_callers, per_caller = 4, 3
    calls = calls_for(actions, make_obs, n_callers * per_caller, explore=0.5)
    # Boltzmann for some: its draw depends on the Q-values, not only on the RNG.
    calls = [
        Call(c.obs, c.strategy, c.explore, 0.05 if i % 3 == 0 else None, c.features)
        for i, c in enumerate(calls)
    ]
    owner = [i % n_callers for i in range(len(calls))]  # interleaved, several per batch

    def executors() -> list[Executor]:
        return [
            Executor(networks={"default": network}, action_names=actions, seed=10 + k)
            for k in range(n_callers)
        ]

    reference = executors()
    want = [act(reference[owner[i]], call) for i, call in enumerate(calls)]
    batched = executors()
    with ActBatcher(max_batch=max_batch) as batcher:
        with batcher.hold():
            futures = [submit(batcher, batched[owner[i]], c) for i, c in enumerate(calls)]
        got = [f.result(WAIT) for f in futures]
    for g, w in zip(got, want, strict=True):
        assert_same(g, w)
    assert [e.rng_state for e in batched] == [e.rng_state for e in reference]
    assert any(w.explored for w in want) and not all(w.explored for w in want)


def test_an_executors_requests_on_two_networks_are_decided_in_submission_order() -> None:
    rng = np.random.default_rng(0)
    first, second = identity(), Recording(rng.standard_normal((8, 8)).astype(np.float32))
    acting = Strategy(skill="other")

    def executor() -> Executor:
        return Executor(networks={"default": first, "other": second}, action_names=names(8), seed=3)

    calls = [
        Call(rng.standard_normal(8).astype(np.float32), acting if i % 2 else None, 0.5)
        for i in range(8)
    ]
    reference = executor()
    want = [act(reference, c) for c in calls]
    first.calls.clear()
    second.calls.clear()
    batched = executor()
    with ActBatcher(max_batch=64) as batcher:
        with batcher.hold():
            futures = [submit(batcher, batched, c) for c in calls]
        got = [f.result(WAIT) for f in futures]
    for g, w in zip(got, want, strict=True):
        assert_same(g, w)
    # Taking both default-network requests first would have reordered the RNG draws.
    assert first.sizes == [1, 1, 1, 1] and second.sizes == [1, 1, 1, 1]


def test_requests_group_by_network_and_shape_oldest_first_up_to_max_batch() -> None:
    a, b = identity(3), AnyLength()
    order = ["a", "b", "a", "b5", "a", "a", "a", "a", "b", "b5"]
    with ActBatcher(max_batch=4) as batcher:
        with batcher.hold():
            futures = []
            for k, tag in enumerate(order):
                executor = Executor(
                    networks={"default": a if tag == "a" else b}, action_names=names(3)
                )
                obs = np.full(5 if tag == "b5" else 3, k, dtype=np.float32)
                futures.append(submit_act(batcher, executor, obs))
        for f in futures:
            f.result(WAIT)
    assert a.sizes == [4, 2]  # the oldest four "a", then the two left
    assert b.sizes == [2, 2]  # shape (3,) and shape (5,) each in their own forward


# -- concurrency ----------------------------------------------------------------------------


def test_many_threads_each_get_their_own_answer() -> None:
    network = identity()
    n_threads, per_thread = 16, 25
    answers: dict[int, list[tuple[np.ndarray, ActResult]]] = {}
    with ActBatcher(max_batch=8, window_s=0.002) as batcher:

        def client(k: int) -> None:
            rng = np.random.default_rng(k)
            executor = Executor(networks={"default": network}, action_names=names(8), seed=k)
            out = []
            for _ in range(per_thread):
                obs = rng.standard_normal(8).astype(np.float32)
                out.append((obs, submit_act(batcher, executor, obs).result(WAIT)))
            answers[k] = out

        threads = [threading.Thread(target=client, args=(k,)) for k in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(WAIT)
    assert sorted(answers) == list(range(n_threads))
    for out in answers.values():
        for obs, result in out:
            np.testing.assert_array_equal(result.q_values, obs)  # its own row, not a neighbour's
            assert result.action == int(np.argmax(obs)) and not result.explored
    assert sum(network.sizes) == n_threads * per_thread


def test_many_asyncio_tasks_each_get_their_own_answer_off_the_event_loop() -> None:
    network = identity()
    n_tasks, per_task = 32, 10

    async def main(batcher: ActBatcher) -> list[list[tuple[np.ndarray, ActResult]]]:
        async def client(k: int) -> list[tuple[np.ndarray, ActResult]]:
            rng = np.random.default_rng(100 + k)
            executor = Executor(networks={"default": network}, action_names=names(8))
            out = []
            for _ in range(per_task):
                obs = rng.standard_normal(8).astype(np.float32)
                out.append((obs, await asyncio.wrap_future(submit_act(batcher, executor, obs))))
            return out

        return await asyncio.gather(*(client(k) for k in range(n_tasks)))

    with ActBatcher(max_batch=16, name="act-batcher-async") as batcher:
        results = asyncio.run(main(batcher))
    assert len(results) == n_tasks
    for out in results:
        for obs, result in out:
            np.testing.assert_array_equal(result.q_values, obs)
            assert result.action == int(np.argmax(obs))
    assert {thread for _, thread in network.calls} == {"act-batcher-async"}
    assert sum(network.sizes) == n_tasks * per_task


# -- errors ---------------------------------------------------------------------------------


def test_an_error_in_one_request_fails_only_that_request() -> None:
    network = identity(3)
    good = np.array([0.0, 2.0, 1.0], dtype=np.float32)
    bad: dict[str, tuple[dict[str, Any], type[Exception], str]] = {
        "shape": ({"obs": np.zeros(4, dtype=np.float32)}, ValueError, r"obs: expected shape"),
        "action": (
            {"strategy": Strategy(action_bias={"JUMP": 1.0})},
            ValueError,
            r"strategy\.action_bias: unknown action 'JUMP'",
        ),
        "skill": ({"strategy": Strategy(skill="nope")}, ValueError, r"strategy\.skill"),
        "explore": ({"explore": 1.5}, ValueError, r"explore: must be in \[0, 1\]"),
        "temperature": ({"temperature": 0.0}, ValueError, r"temperature: must be > 0"),
        "feature": (
            {
                "strategy": Strategy(
                    rules=[StrategyRule(when=[Condition(feature="x", op=">", value=0)], epsilon=1)]
                ),
                "features": {"x": "high"},
            },
            TypeError,
            "not supported between",
        ),
    }
    with ActBatcher(max_batch=64) as batcher:
        with batcher.hold():
            futures = {}
            for i, (label, (kwargs, _, _)) in enumerate(bad.items()):
                futures[f"good{i}"] = submit_act(
                    batcher, Executor(networks={"default": network}, action_names=names(3)), good
                )
                obs = kwargs.pop("obs", good)
                futures[label] = submit_act(
                    batcher,
                    Executor(networks={"default": network}, action_names=names(3)),
                    obs,
                    **kwargs,
                )
        for label, (_, error, message) in bad.items():
            with pytest.raises(error, match=message):
                futures[label].result(WAIT)
        for label, future in futures.items():
            if label.startswith("good"):
                assert future.result(WAIT).action == 1
    # The requests that got past `prepare` (good ones, and the three failing in `decide`) rode
    # in one forward: the failures did not break the batch.
    assert network.sizes == [len(bad) + 3]


class Fragile(nn.Module):
    """Q = obs, but a forward raises when any row starts with 999."""

    obs_shape = (3,)
    n_actions = 3

    def __init__(self) -> None:
        super().__init__()
        self.sizes: list[int] = []

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self.sizes.append(obs.shape[0])
        if bool((obs[:, 0] == 999).any()):
            raise RuntimeError("poisoned observation")
        return obs.float() * 1.0


def test_a_forward_that_fails_on_one_row_fails_only_that_request() -> None:
    network = Fragile()
    rng = np.random.default_rng(0)
    observations = [rng.standard_normal(3).astype(np.float32) for _ in range(5)]
    observations[2][0] = 999
    with ActBatcher(max_batch=64) as batcher:
        with batcher.hold():
            futures = [
                submit_act(
                    batcher, Executor(networks={"default": network}, action_names=names(3)), o
                )
                for o in observations
            ]
        with pytest.raises(RuntimeError, match="poisoned"):
            futures[2].result(WAIT)
        for i in (0, 1, 3, 4):
            np.testing.assert_array_equal(futures[i].result(WAIT).q_values, observations[i])
    assert network.sizes == [5, 1, 1, 1, 1, 1]  # the stacked forward, then each alone


def test_a_full_queue_raises_and_frees_up_once_served() -> None:
    network = identity(3)
    executor = Executor(networks={"default": network}, action_names=names(3))
    obs = np.array([1.0, 0.0, 0.0], dtype=np.float32)
    with ActBatcher(max_queue=3) as batcher:
        with batcher.hold():
            futures = [submit_act(batcher, executor, obs) for _ in range(3)]
            assert batcher.queued == 3
            with pytest.raises(QueueFullError, match=r"queue full \(3 requests waiting"):
                submit_act(batcher, executor, obs)
        assert [f.result(WAIT).action for f in futures] == [0, 0, 0]
        assert submit_act(batcher, executor, obs).result(WAIT).action == 0


def test_a_cancelled_request_is_skipped_and_draws_nothing() -> None:
    network = identity()
    rng = np.random.default_rng(0)
    calls = [Call(rng.standard_normal(8).astype(np.float32), explore=0.5) for _ in range(3)]
    reference = Executor(networks={"default": network}, action_names=names(8), seed=5)
    want = [act(reference, calls[0]), act(reference, calls[2])]
    batched = Executor(networks={"default": network}, action_names=names(8), seed=5)
    with ActBatcher() as batcher:
        with batcher.hold():
            futures = [submit(batcher, batched, c) for c in calls]
            assert futures[1].cancel()
        for got, w in zip([futures[0].result(WAIT), futures[2].result(WAIT)], want, strict=True):
            assert_same(got, w)
    assert batched.rng_state == reference.rng_state


# -- close and bounds -------------------------------------------------------------------------


def test_close_fails_pending_requests_and_stops_the_worker() -> None:
    network = identity(3)
    executor = Executor(networks={"default": network}, action_names=names(3))
    obs = np.ones(3, dtype=np.float32)
    batcher = ActBatcher(name="act-batcher-closing")
    with batcher.hold():
        futures = [submit_act(batcher, executor, obs) for _ in range(4)]
        batcher.close()
    for f in futures:
        with pytest.raises(BatcherClosedError, match="closed before this request was served"):
            f.result(WAIT)
    with pytest.raises(BatcherClosedError, match="closed"):
        submit_act(batcher, executor, obs)
    batcher.close()  # idempotent
    assert "act-batcher-closing" not in {t.name for t in threading.enumerate()}
    assert network.sizes == []


class Gate(nn.Module):
    """Q = obs; a forward signals that it started and waits to be released."""

    obs_shape = (3,)
    n_actions = 3

    def __init__(self) -> None:
        super().__init__()
        self.started, self.release = threading.Event(), threading.Event()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        self.started.set()
        assert self.release.wait(WAIT)
        return obs.float() * 1.0


def test_close_lets_the_batch_in_flight_finish() -> None:
    network = Gate()
    executor = Executor(networks={"default": network}, action_names=names(3))
    batcher = ActBatcher(name="act-batcher-draining")
    in_flight = submit_act(batcher, executor, np.array([0.0, 0.0, 1.0], dtype=np.float32))
    assert network.started.wait(WAIT)
    queued = submit_act(batcher, executor, np.ones(3, dtype=np.float32))
    closing = threading.Thread(target=batcher.close)
    closing.start()
    with pytest.raises(BatcherClosedError):
        queued.result(WAIT)  # failed by close while the forward still runs
    network.release.set()
    closing.join(WAIT)
    assert not closing.is_alive()
    assert in_flight.result(WAIT).action == 2
    assert "act-batcher-draining" not in {t.name for t in threading.enumerate()}


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_batch": 0}, "max_batch"),
        ({"max_batch": MAX_BATCH_LIMIT + 1}, "max_batch"),
        ({"window_s": -0.001}, "window_s"),
        ({"window_s": MAX_WINDOW_S + 0.001}, "window_s"),
        ({"max_queue": 0}, "max_queue"),
        ({"alone_s": -0.001}, "alone_s"),
        ({"alone_s": MAX_ALONE_S + 0.001}, "alone_s"),
    ],
)
def test_bounds_are_refused_naming_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field}: must be"):
        ActBatcher(**kwargs)


def test_the_settings_bounds_are_the_batchers() -> None:
    defaults = Settings()
    assert (
        defaults.act_batch_max,
        defaults.act_batch_window_ms,
        defaults.act_batch_queue,
        defaults.act_batch_alone_ms,
    ) == (32, 2.0, 1024, 20.0)
    for settings in (
        Settings(act_batch_max=1, act_batch_window_ms=0, act_batch_queue=1, act_batch_alone_ms=0),
        Settings(
            act_batch_max=MAX_BATCH_LIMIT,
            act_batch_window_ms=MAX_WINDOW_S * 1000,
            act_batch_alone_ms=MAX_ALONE_S * 1000,
        ),
    ):
        ActBatcher(
            max_batch=settings.act_batch_max,
            window_s=settings.act_batch_window_ms / 1000,
            max_queue=settings.act_batch_queue,
            alone_s=settings.act_batch_alone_ms / 1000,
        ).close()
    for bad in (
        {"act_batch_max": 0},
        {"act_batch_max": MAX_BATCH_LIMIT + 1},
        {"act_batch_window_ms": MAX_WINDOW_S * 1000 + 1},
        {"act_batch_window_ms": -1},
        {"act_batch_queue": 0},
        {"act_batch_alone_ms": -1},
        {"act_batch_alone_ms": MAX_ALONE_S * 1000 + 1},
    ):
        with pytest.raises(ValidationError, match=next(iter(bad))):
            Settings(**bad)


# -- the window waits only for callers just answered -------------------------------------------


def test_returners_are_expected_for_one_window_after_their_answer() -> None:
    returners = Returners(window_s=0.002)
    assert returners.expected_until("net", now=0.0) is None  # nobody answered: no wait
    returners.answered(1, "net", at=1.000)
    returners.answered(2, "net", at=1.001)
    returners.answered(3, "other", at=1.000)
    assert returners.expected_until("net", now=1.0015) == pytest.approx(1.002)
    returners.returned(1)  # caller 1 asked again
    assert returners.expected_until("net", now=1.0015) == pytest.approx(1.003)
    assert returners.expected_until("net", now=1.003) is None  # caller 2 did not come back
    assert returners.expected_until("other", now=1.0015) is None  # forgotten with the rest
