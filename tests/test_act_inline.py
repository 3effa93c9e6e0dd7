"""`ActBatcher.claim_inline`: a caller that is alone acts without the batcher's thread, and
only then. Who is alone is decided on times passed in (`Activity`) or on a frozen clock, so
nothing here depends on how fast the machine is."""

from __future__ import annotations

import numpy as np
import pytest
from batched_acts import submit_act
from torch import nn

from hybrid_agent.executor import Executor
from hybrid_agent.serving.batching import ActBatcher, Activity

WAIT = 60.0  # seconds: only so that a bug fails the test instead of hanging it


class Doubling(nn.Module):
    """Q = 2 * obs."""

    obs_shape = (3,)
    n_actions = 3

    def forward(self, obs):  # type: ignore[no-untyped-def]
        return obs.float() * 2.0


def executor_of(network: nn.Module) -> Executor:
    return Executor(networks={"default": network}, action_names=["A", "B", "C"])


@pytest.fixture
def frozen(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """The batcher's clock, stopped at 100 s; a test moves it by setting ``frozen[0]``."""
    now = [100.0]
    monkeypatch.setattr("hybrid_agent.serving.batching.time.monotonic", lambda: now[0])
    return now


def test_a_caller_is_alone_until_another_caller_of_its_network_asks() -> None:
    activity = Activity(alone_s=0.02)
    assert activity.alone(1, "net", now=0.0)  # nobody asked yet
    activity.asked(1, "net", at=1.000)
    assert activity.alone(1, "net", now=1.001)  # its own asking does not count
    activity.asked(2, "net", at=1.005)
    assert not activity.alone(1, "net", now=1.010)
    assert not activity.alone(2, "net", now=1.010)  # caller 1 asked 10 ms ago
    activity.asked(3, "other", at=1.010)
    assert activity.alone(2, "net", now=1.021)  # caller 1: 21 ms ago; caller 3: another network
    assert not activity.alone(1, "other", now=1.021)
    assert activity.alone(1, "other", now=1.030)  # caller 3 is forgotten after 20 ms


def test_a_lone_caller_may_act_inline_and_a_second_one_may_not(frozen: list[float]) -> None:
    network = Doubling()
    first, second = executor_of(network), executor_of(network)
    with ActBatcher(alone_s=0.02) as batcher:
        assert batcher.claim_inline(first, network)
        assert batcher.claim_inline(first, network)  # still alone: only itself asked
        assert not batcher.claim_inline(second, network)  # the first asked 0 s ago
        assert not batcher.claim_inline(first, network)  # and now the second has
        frozen[0] += 0.021
        assert batcher.claim_inline(first, network)  # the second is gone
        # A caller of another network does not count.
        assert batcher.claim_inline(executor_of(Doubling()), Doubling())


def test_nobody_acts_inline_while_requests_are_queued_held_or_served(
    frozen: list[float],
) -> None:
    network = Doubling()
    alone, other = executor_of(network), executor_of(Doubling())
    with ActBatcher(alone_s=0.02) as batcher:
        with batcher.hold():
            assert not batcher.claim_inline(alone, network)  # held: requests are to queue
            queued = submit_act(batcher, other, np.ones(3, dtype=np.float32))
        # Released: the queued request is served by the worker, then the batcher is idle.
        assert queued.result(WAIT).action == 0
        frozen[0] += 1.0  # the other caller is forgotten
        assert batcher.claim_inline(alone, network)
        with batcher.hold():
            submit_act(batcher, other, np.ones(3, dtype=np.float32))
            frozen[0] += 1.0
            assert not batcher.claim_inline(alone, network)  # queued, even if not held
    with ActBatcher(alone_s=0.02) as closed:
        pass
    assert not closed.claim_inline(alone, network)


def test_alone_s_zero_batches_every_act(frozen: list[float]) -> None:
    network = Doubling()
    with ActBatcher(alone_s=0.0) as batcher:
        assert not batcher.claim_inline(executor_of(network), network)
