"""``/v1/sessions``: act for the caller's env observation by observation, or step a server env.

The act path is the latency-critical one: it runs on the event loop (an MLP forward pass is
tens of microseconds; a thread hop would cost more), writes nothing to the database, and
answers with pre-serialised JSON. Image-observation models (a CNN forward costs milliseconds)
go through the app's act batcher instead: acts of different sessions of one model that arrive
together share one forward, run on the batcher's thread. Sessions with the LLM planner are the
exception to both: a planner call may wait on HTTP (``sync`` mode), so their act and step run
in the thread pool.
"""

from __future__ import annotations

import asyncio
import re
import secrets
import time
from typing import Any

from fastapi import APIRouter, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError
from starlette.types import ASGIApp, Receive, Scope, Send

from api.auth import route_path
from api.deps import ExecutorsDep, MetricsDep, SessionsDep
from api.errors import (
    ProblemError,
    body_validation_problem,
    not_found,
    problem_responses,
    unprocessable,
)
from api.metrics import Metrics
from api.params import SessionId
from api.schemas import (
    ActRequest,
    Decision,
    PlannerPublic,
    ResetRequest,
    SessionCreate,
    SessionLinks,
    SessionPublic,
    StepRequest,
    StepResponse,
)
from api.validation import check_env_id, parse_observation
from hybrid_agent.executor.batching import ActBatcher, QueueFullError
from hybrid_agent.planning import PlannedStep
from hybrid_agent.serving import (
    ActOutcome,
    EpisodeOverError,
    ModelError,
    Session,
    SessionLimitError,
    SessionManager,
    StepOutcome,
)
from hybrid_agent.store import is_id

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])
JSON = "application/json"


def _session(sessions: SessionManager, session_id: str) -> Session:
    try:
        if not is_id(session_id):
            raise KeyError(session_id)
        return sessions.get(session_id)
    except KeyError:
        raise not_found("session", session_id) from None


def _public(session: Session, sessions: SessionManager) -> SessionPublic:
    model = session.model
    base = f"/v1/sessions/{session.id}"
    agent = session.agent
    return SessionPublic(
        id=session.id,
        env_id=model.env_id,
        model=model.name,
        untrained=model.untrained,
        client_env=session.client_env,
        action_names=model.action_names,
        observation_shape=list(model.obs_shape),
        observation_dtype=str(model.obs_dtype),
        planner=(
            PlannerPublic(
                kind=session.planner_kind,
                mode=agent.cadence.mode,
                every_n=agent.cadence.every_n,
            )
            if session.planner_kind is not None
            else None
        ),
        skills=agent.executor.skills,
        step=session.step_count,
        episode_return=session.episode_return,
        done=session.done,
        idle_timeout_s=sessions.ttl_s,
        links=SessionLinks(
            self=base,
            act=f"{base}/act" if session.client_env else None,
            step=None if session.client_env else f"{base}/step",
            reset=f"{base}/reset",
        ),
    )


def _decision(session: Session, d: ActOutcome) -> Decision:
    r = d.result
    return Decision(
        action=r.action,
        action_name=session.model.action_names[r.action],
        q_values=r.q_values.tolist(),
        skill=r.skill,
        epsilon=r.epsilon,
        explored=r.explored,
        step=d.step,
        strategy=d.strategy,
        strategy_source=d.strategy_source,
    )


@router.post(
    "",
    name="create_session",
    status_code=status.HTTP_201_CREATED,
    response_model=SessionPublic,
    responses=problem_responses(422, 429),
)
def create_session(
    body: SessionCreate,
    response: Response,
    sessions: SessionsDep,
    executors: ExecutorsDep,
    metrics: MetricsDep,
) -> SessionPublic:
    """Open a session for the caller's env (``client_env``) or for an env the service runs."""
    check_env_id(body.env_id)
    try:
        resolved = executors.resolve(body.env_id, body.model)
    except ModelError as e:
        raise unprocessable("body.model", str(e), "unknown_model") from None
    try:
        session = sessions.open(
            model=resolved,
            options=body.planner,
            client_env=body.client_env,
            seed=body.seed if body.seed is not None else secrets.randbelow(2**31),
            explore=body.epsilon,
            on_call=metrics.count_planner_call,
        )
    except SessionLimitError as e:
        raise ProblemError(429, str(e), kind="too-many-sessions") from None
    metrics.sessions_open.set(len(sessions))
    response.headers["Location"] = f"/v1/sessions/{session.id}"
    return _public(session, sessions)


@router.get(
    "/{session_id}",
    name="get_session",
    response_model=SessionPublic,
    responses=problem_responses(404),
)
def get_session(session_id: SessionId, sessions: SessionsDep) -> SessionPublic:
    return _public(_session(sessions, session_id), sessions)


def _act_request(session_id: str, raw_body: bytes, state: Any) -> tuple[ActRequest, Session, Any]:
    """The validated body, the session and the observation of an act request."""
    try:
        body = ActRequest.model_validate_json(raw_body)
    except ValidationError as e:
        raise body_validation_problem(e) from None
    session = _session(state.sessions, session_id)
    if not session.client_env:
        raise ProblemError(409, "this session runs a server-side env: use step", kind="wrong-mode")
    model = session.model
    obs = parse_observation(
        body.observation, body.observation_b64, shape=model.obs_shape, dtype=model.obs_dtype
    )
    return body, session, obs


def _begin_act(session: Session, body: ActRequest, obs: Any) -> PlannedStep:
    try:
        return session.begin_act(
            obs,
            reward=body.reward,
            lives=body.lives,
            episode_start=body.episode_start,
            features=body.features,
        )
    except ValueError as e:
        raise ProblemError(422, str(e), kind="invalid-features") from None


def _answer(state: Any, session: Session, outcome: ActOutcome, start: float) -> Response:
    metrics: Metrics = state.metrics
    metrics.act_latency.labels(session.model.name or "untrained").observe(
        time.perf_counter() - start
    )
    return Response(_decision(session, outcome).model_dump_json(), media_type=JSON)


def act(session_id: str, raw_body: bytes, state: Any) -> Response:
    """``POST /v1/sessions/{id}/act``: shared by the route and by :class:`ActFastPath`.

    Validates the body straight from its bytes with pydantic, takes the services from
    ``app.state`` (what SessionsDep and MetricsDep read too) and answers with pre-serialised
    JSON. Raises :class:`ProblemError` for anything the caller got wrong.
    """
    return _act_parsed(state, *_act_request(session_id, raw_body, state))


def _act_parsed(state: Any, body: ActRequest, session: Session, obs: Any) -> Response:
    start = time.perf_counter()
    with session.lock:
        outcome = _act_locked(session, body, obs)
    return _answer(state, session, outcome, start)


def _act_locked(session: Session, body: ActRequest, obs: Any) -> ActOutcome:
    """One act with its forward here, on this thread; the caller holds ``session.lock``."""
    planned = _begin_act(session, body, obs)
    result = session.agent.executor.act(
        obs, planned.strategy, explore=session.agent.explore, features=planned.features
    )
    return session.end_act(planned, result)


async def act_batched(
    session_id: str, raw_body: bytes, state: Any, batcher: ActBatcher
) -> Response:
    """:func:`act` with the forward pass done by the act batcher, shared with the acts of other
    sessions of the same model that arrive together (one forward for all of them, off the
    event loop). Same answers and errors as :func:`act`; 429 when the batcher's queue is full.
    A session that acts alone (``ActBatcher.claim_inline``), one whose lock is taken (a
    concurrent act of the same session) or one that is not batched (:attr:`Session.batched`)
    is served as :func:`act` serves it."""
    body, session, obs = _act_request(session_id, raw_body, state)
    if not session.batched:
        return _act_parsed(state, body, session, obs)
    if not session.lock.acquire(blocking=False):
        # Waiting for the lock on the event loop would stall it: wait in a thread instead.
        return await run_in_threadpool(act, session_id, raw_body, state)
    start = time.perf_counter()
    executor = session.agent.executor
    if batcher.claim_inline(executor, executor.networks[executor.default]):
        # Alone (no other session of this model acting): a hand-off to the batcher's thread
        # would only add latency, so act here as `act` does.
        try:
            outcome = _act_locked(session, body, obs)
        finally:
            session.lock.release()
        state.metrics.act_inline.inc()
        return _answer(state, session, outcome, start)
    try:
        batcher.ensure_room()  # before the session's step begins: a 429 leaves it as it was
        planned = _begin_act(session, body, obs)
        future = batcher.submit(
            session.agent.executor,
            obs,
            planned.strategy,
            session.agent.explore,
            features=planned.features,
        )
    except QueueFullError as e:
        session.lock.release()
        raise ProblemError(429, str(e), kind="busy", headers={"Retry-After": "1"}) from None
    except BaseException:
        session.lock.release()
        raise
    try:
        result = await asyncio.wrap_future(future)
    except asyncio.CancelledError:
        # The client went away. The worker may still be deciding with this session's
        # executor (its RNG): the lock goes only once the request is done or dropped.
        future.add_done_callback(lambda _: session.lock.release())
        raise
    except BaseException:
        session.lock.release()
        raise
    try:
        outcome = session.end_act(planned, result)
    finally:
        session.lock.release()
    return _answer(state, session, outcome, start)


@router.post(
    "/{session_id}/act",
    name="act_session",
    response_model=Decision,
    responses=problem_responses(404, 409, 422, 429),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {JSON: {"schema": ActRequest.model_json_schema()}},
        }
    },
)
async def act_session(session_id: SessionId, request: Request) -> Response:
    """The action for one observation of the caller's env, its Q-values and the strategy.

    Served by :class:`ActFastPath` in the app; this route documents it and serves it when the
    app is built without the fast path.
    """
    return await act_off_loop_if_needed(session_id, await request.body(), request.app.state)


def _blocks(state: Any, session_id: str) -> bool:
    """Whether this session's decisions may wait on I/O (``Session.waits_on_io``)."""
    try:
        return bool(state.sessions.get(session_id).waits_on_io)
    except KeyError:
        return False


async def act_off_loop_if_needed(session_id: str, raw_body: bytes, state: Any) -> Response:
    if _blocks(state, session_id):
        return await run_in_threadpool(act, session_id, raw_body, state)
    batcher: ActBatcher | None = getattr(state, "act_batcher", None)
    if batcher is not None:
        return await act_batched(session_id, raw_body, state, batcher)
    return act(session_id, raw_body, state)


class ActFastPath:
    """Pure ASGI middleware answering ``POST /v1/sessions/{id}/act`` without FastAPI routing.

    FastAPI's per-request machinery (route matching, dependency resolution, body handling)
    costs more CPU than the MLP forward pass it wraps; on this path it is the difference
    between meeting the latency target and not. Same function, same errors as the route; it
    sits inside the metrics, API-key and body-limit middleware, so those apply unchanged.
    """

    _PATH = re.compile(r"^/v1/sessions/([^/]+)/act$")

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self._route = next(r for r in router.routes if getattr(r, "name", None) == "act_session")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        match = self._PATH.match(route_path(scope)) if scope["type"] == "http" else None
        if match is None or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        scope["route"] = self._route  # the route template, for the latency histogram
        chunks = []
        try:
            while True:
                # BodyLimitMiddleware's receive raises a 413 ProblemError past the limit.
                message = await receive()
                if message["type"] == "http.disconnect":
                    return
                chunks.append(message.get("body", b""))
                if not message.get("more_body", False):
                    break
            response = await act_off_loop_if_needed(
                match.group(1), b"".join(chunks), scope["app"].state
            )
        except ProblemError as e:
            if e.status_code == 413:  # the rest of the body is unread: this connection is done
                e.headers = {**(e.headers or {}), "Connection": "close"}
            response = e.as_response(scope["path"])
        await response(scope, receive, send)


@router.post(
    "/{session_id}/step",
    name="step_session",
    response_model=StepResponse,
    responses=problem_responses(404, 409, 422),
)
async def step_session(
    session_id: SessionId,
    sessions: SessionsDep,
    metrics: MetricsDep,
    body: StepRequest | None = None,
) -> Response:
    """The executor acts on the server-side env, which takes one step."""
    session = _session(sessions, session_id)
    if session.client_env:
        raise ProblemError(
            409, "this session acts for a client-side env: use act", kind="wrong-mode"
        )
    body = body or StepRequest()
    n_actions = len(session.model.action_names)
    if body.action is not None and body.action >= n_actions:
        raise unprocessable("body.action", f"must be < {n_actions} (the env's actions)")
    start = time.perf_counter()
    try:
        if session.waits_on_io:  # may wait on HTTP: not on the event loop
            outcome = await run_in_threadpool(_locked_step, session, body.action)
        else:
            outcome = _locked_step(session, body.action)
    except EpisodeOverError as e:
        raise ProblemError(409, str(e), kind="episode-over") from None
    metrics.act_latency.labels(session.model.name or "untrained").observe(
        time.perf_counter() - start
    )
    d = _decision(session, outcome.decision)
    result = StepResponse(
        **d.model_dump(exclude={"action", "action_name"}),
        action=outcome.action,
        action_name=session.model.action_names[outcome.action],
        overridden=outcome.action != outcome.decision.result.action,
        reward=outcome.reward,
        terminated=outcome.terminated,
        truncated=outcome.truncated,
        lives=outcome.lives,
        life_lost=outcome.life_lost,
        episode_return=session.episode_return,
        observation=outcome.observation.tolist() if body.include_observation else None,
    )
    return Response(result.model_dump_json(), media_type=JSON)


def _locked_step(session: Session, action: int | None) -> StepOutcome:
    with session.lock:
        return session.step(action)


@router.post(
    "/{session_id}/reset",
    name="reset_session",
    response_model=SessionPublic,
    responses=problem_responses(404),
)
def reset_session(
    session_id: SessionId, sessions: SessionsDep, body: ResetRequest | None = None
) -> SessionPublic:
    """Start a new episode (the server env is reset; the planner starts over)."""
    session = _session(sessions, session_id)
    with session.lock:
        session.start_episode(seed=body.seed if body is not None else None)
    return _public(session, sessions)


@router.delete(
    "/{session_id}",
    name="delete_session",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=problem_responses(404),
)
def delete_session(session_id: SessionId, sessions: SessionsDep, metrics: MetricsDep) -> Response:
    """Close the session and free what it holds."""
    if not (is_id(session_id) and sessions.close(session_id)):
        raise not_found("session", session_id)
    metrics.sessions_open.set(len(sessions))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
