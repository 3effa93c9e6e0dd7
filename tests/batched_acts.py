"""`Executor.act` through an `ActBatcher`, as the agent step's prepare / conclude do it: the
batcher's tests compare it with `Executor.act` itself."""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future

import numpy as np
import numpy.typing as npt

from hybrid_agent.contracts import Strategy
from hybrid_agent.executor import Executor
from hybrid_agent.executor.executor import ActResult
from hybrid_agent.serving.batching import ActBatcher


def submit_act(
    batcher: ActBatcher,
    executor: Executor,
    obs: npt.ArrayLike,
    strategy: Strategy | None = None,
    explore: float | None = None,
    *,
    temperature: float | None = None,
    features: Mapping[str, float] | None = None,
) -> Future[ActResult]:
    """`executor.act(obs, strategy, explore, ...)` with its forward run by ``batcher``; a
    request that fails ``prepare`` fails its own future."""
    try:
        prepared = executor.prepare(np.array(obs), strategy)
    except Exception as error:
        failed: Future[ActResult] = Future()
        failed.set_exception(error)
        return failed
    return batcher.submit(
        executor,
        prepared.network,
        prepared.obs,
        lambda q: executor.decide(prepared, q, explore, temperature=temperature, features=features),
    )
