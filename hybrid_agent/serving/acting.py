"""How an act or a step of a session takes the session's lock, inline or batched.

The act path is the latency-critical one. Its order of preference:

- A session whose decisions may wait on I/O (``Session.waits_on_io``: an LLM planner in
  ``sync`` mode) acts in a worker thread, never on the event loop.
- A session that is not batched (``Session.batched``: vector observations, whose MLP forward
  costs less than the hand-off to the batcher) acts inline, on the calling thread.
- A batched session whose lock is taken (a concurrent act of the same session) waits for it in
  a worker thread: waiting on the event loop would stall it.
- A batched session that acts alone (``ActBatcher.claim_inline``) acts inline too: a hand-off
  would only add latency.
- Otherwise the act's step is prepared here (``Session.begin_act``), its row goes to the act
  batcher, which finishes it on its thread with the agent step's ``conclude``, and the session
  is told its action (``Session.answered``). The lock is held from before the step begins
  until the answer is in, so the session's executor (its RNG) is used by one thread at a time;
  when the caller goes away meanwhile, the lock goes only once the batcher is done with it.

``QueueFullError`` (the batcher's queue is full) leaves the session as it was; the web layer
answers it with 429. ``InvalidFeaturesError`` (features the env's describer lacks) changes
nothing either; the web layer answers 422.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

from hybrid_agent.executor.step import Decision
from hybrid_agent.serving.batching import ActBatcher
from hybrid_agent.serving.sessions import ActInput, Session, StepOutcome


@dataclass(frozen=True, slots=True)
class Acted:
    decision: Decision
    inline: bool  # a batched session that acted alone, without the batcher


def act_now(session: Session, given: ActInput) -> Decision:
    """One act with its forward on this thread, under the session's lock."""
    with session.lock:
        return session.act(given)


async def act(session: Session, given: ActInput, batcher: ActBatcher | None) -> Acted:
    """One act of ``session``, by the order of preference of this module's docstring."""
    if session.waits_on_io:
        return Acted(await asyncio.to_thread(act_now, session, given), False)
    if batcher is None or not session.batched:
        return Acted(act_now(session, given), False)
    if not session.lock.acquire(blocking=False):
        return Acted(await asyncio.to_thread(act_now, session, given), False)
    executor = session.agent.executor
    if batcher.claim_inline(session.decider, executor.networks[executor.default]):
        try:
            return Acted(session.act(given), True)
        finally:
            session.lock.release()
    try:
        batcher.ensure_room()  # before the step begins: a refusal leaves the session as it was
        prepared = session.begin_act(given)
        future = batcher.submit(
            session.decider,
            prepared.act.network,
            prepared.act.obs,
            lambda q: session.decider.conclude(prepared, q),
        )
    except BaseException:
        session.lock.release()
        raise
    try:
        decision = await asyncio.wrap_future(future)
    except asyncio.CancelledError:
        # The client went away. The batcher may still be deciding with this session's
        # executor (its RNG): the lock goes only once the request is done or dropped.
        future.add_done_callback(lambda _: session.lock.release())
        raise
    except BaseException:
        session.lock.release()
        raise
    try:
        return Acted(session.answered(decision), False)
    finally:
        session.lock.release()


async def step(session: Session, action: int | None) -> StepOutcome:
    """One step of a server-side env under the session's lock (in a worker thread when its
    decisions may wait on I/O). ``action`` overrides the executor's choice."""
    if session.waits_on_io:
        return await asyncio.to_thread(_step_now, session, action)
    return _step_now(session, action)


def _step_now(session: Session, action: int | None) -> StepOutcome:
    with session.lock:
        return session.step(action)
