"""``/v1/sessions``: act for the caller's env observation by observation, or step a server env.

HTTP only: parse, look up, map errors, answer. Where an act runs (inline on the event loop,
in a worker thread, or batched with other sessions' acts) and how it holds the session's lock
is ``hybrid_agent/serving/acting.py``'s. The act path writes nothing to the database and
answers with pre-serialised JSON, through :class:`ActFastPath` (no FastAPI routing).
"""

from __future__ import annotations

import re
import secrets
import time
from typing import Any

from fastapi import APIRouter, Request, Response, status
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
from hybrid_agent.executor.step import Decision as Decided
from hybrid_agent.serving import (
    ActInput,
    EpisodeOverError,
    InvalidFeaturesError,
    ModelError,
    Session,
    SessionLimitError,
    SessionManager,
    acting,
)
from hybrid_agent.serving.batching import QueueFullError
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


def _decision(session: Session, d: Decided) -> Decision:
    assert d.q_values is not None  # a session's steps always run the forward
    return Decision(
        action=d.action,
        action_name=session.model.action_names[d.action],
        executor_action=d.executor_action,
        q_values=d.q_values.tolist(),
        skill=d.skill,
        epsilon=d.epsilon,
        explored=d.explored,
        step=d.step,
        strategy=d.strategy,
        strategy_source=d.strategy_source,
        lookahead=d.lookahead,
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


def _act_request(session_id: str, raw_body: bytes, state: Any) -> tuple[Session, ActInput]:
    """The session and the validated act of an act request's body."""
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
    given = ActInput(
        obs,
        reward=body.reward,
        lives=body.lives,
        episode_start=body.episode_start,
        features=body.features,
    )
    return session, given


async def act(session_id: str, raw_body: bytes, state: Any) -> Response:
    """``POST /v1/sessions/{id}/act``: shared by the route and by :class:`ActFastPath`.

    Validates the body straight from its bytes with pydantic, takes the services from
    ``app.state`` (what SessionsDep and MetricsDep read too) and answers with pre-serialised
    JSON. Raises :class:`ProblemError` for anything the caller got wrong, and 429 when the act
    batcher's queue is full.
    """
    session, given = _act_request(session_id, raw_body, state)
    start = time.perf_counter()
    try:
        acted = await acting.act(session, given, getattr(state, "act_batcher", None))
    except InvalidFeaturesError as e:
        raise ProblemError(422, str(e), kind="invalid-features") from None
    except QueueFullError as e:
        raise ProblemError(429, str(e), kind="busy", headers={"Retry-After": "1"}) from None
    metrics: Metrics = state.metrics
    if acted.inline:
        metrics.act_inline.inc()
    metrics.act_latency.labels(session.model.name or "untrained").observe(
        time.perf_counter() - start
    )
    return Response(_decision(session, acted.decision).model_dump_json(), media_type=JSON)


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
    return await act(session_id, await request.body(), request.app.state)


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
            response = await act(match.group(1), b"".join(chunks), scope["app"].state)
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
        outcome = await acting.step(session, body.action)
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
        overridden=outcome.action != outcome.decision.action,
        reward=outcome.reward,
        terminated=outcome.terminated,
        truncated=outcome.truncated,
        lives=outcome.lives,
        life_lost=outcome.life_lost,
        episode_return=session.episode_return,
        observation=outcome.observation.tolist() if body.include_observation else None,
    )
    return Response(result.model_dump_json(), media_type=JSON)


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
