"""The app factory: ``create_app(settings)`` builds the FastAPI app with its lifespan.

The lifespan speaks for HTTP only: it starts a :class:`hybrid_agent.serving.ServiceRuntime`
(store and migrations, instance lease, recovery of what a previous run left behind, model
registration, episode runner, sessions, act batcher, job supervisor, and the threads that renew
the lease and close idle sessions), puts its parts on ``app.state`` for the routers and
dependencies, enters the hooks listed in ``api.routers.LIFESPANS``, and stops the runtime at
shutdown.
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack, asynccontextmanager

from fastapi import FastAPI
from fastapi.routing import APIRoute

import hybrid_agent
from api import console
from api.auth import APIKeyMiddleware, document_api_keys
from api.errors import install_error_handlers
from api.metrics import Metrics
from api.middleware import BodyLimitMiddleware, MetricsMiddleware
from api.routers import LIFESPANS, ROUTERS, system
from api.routers.sessions import ActFastPath
from hybrid_agent.config import Settings, get_settings
from hybrid_agent.serving import ServiceRuntime
from hybrid_agent.training.supervisor import SupervisorOptions


def _operation_id(route: APIRoute) -> str:
    # Stable operation ids for generated clients: the route's name (unique per app).
    return route.name


def _runtime(app: FastAPI) -> ServiceRuntime:
    """The app's runtime, built from its settings and ``create_app``'s knobs. An
    ``app.state.job_options`` (a :class:`SupervisorOptions`) set before startup tunes the job
    supervisor — tests use that for short heartbeat timeouts."""
    settings: Settings = app.state.settings
    metrics: Metrics = app.state.metrics
    job_options: SupervisorOptions | None = getattr(app.state, "job_options", None)
    return ServiceRuntime(
        settings,
        episode_workers=app.state.episode_workers,
        session_ttl_s=app.state.session_ttl_s,
        max_sessions=app.state.max_sessions,
        job_options=job_options,
        on_call=metrics.count_planner_call,
        on_finished=metrics.count_episode,
        on_batch=lambda size, _seconds: metrics.act_batch_size.observe(size),
        on_sessions=metrics.sessions_open.set,
    )


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    runtime = _runtime(app)
    app.state.runtime = runtime
    try:
        # Off the event loop: it migrates the database and loads models (and, with the Ray
        # backend, connects to a cluster). A failed start has stopped what it started.
        await asyncio.to_thread(runtime.start)
        app.state.store = runtime.store
        app.state.owner = runtime.owner
        app.state.models_skipped = runtime.models_skipped
        app.state.executors = runtime.executors
        app.state.runner = runtime.runner
        app.state.sessions = runtime.sessions
        app.state.act_batcher = runtime.act_batcher
        app.state.jobs = runtime.jobs
        async with AsyncExitStack() as hooks:
            for hook in LIFESPANS:
                await hooks.enter_async_context(hook(app))
            # Everything loaded so far (torch, models, routes) lives as long as the process:
            # moving it out of the collector's reach turns a ~60 ms full collection, which
            # would land on some request's latency, into a short one.
            gc.collect()
            gc.freeze()
            app.state.ready = True
            yield
            app.state.ready = False
    finally:
        app.state.ready = False
        await asyncio.to_thread(runtime.stop)


def create_app(
    settings: Settings | None = None,
    *,
    episode_workers: int = 2,
    session_ttl_s: float = 900.0,
    max_sessions: int = 256,
    act_fast_path: bool = True,
) -> FastAPI:
    """The service; ``settings`` default to :func:`hybrid_agent.config.get_settings`.

    ``episode_workers`` threads run accepted episodes (the rest wait, ``queued``); sessions
    idle for ``session_ttl_s`` are closed, and at most ``max_sessions`` may be open.
    ``act_fast_path`` serves the act route without FastAPI's routing (same code, less CPU).
    """
    settings = settings or get_settings()
    app = FastAPI(
        title="hybrid_agent",
        version=hybrid_agent.__version__,
        description=(
            "A DQN executor acts on every step; a planner (rules or an OpenAI-compatible LLM) "
            "is consulted every N steps. Errors are RFC 9457 application/problem+json."
        ),
        lifespan=_lifespan,
        generate_unique_id_function=_operation_id,
    )
    app.state.settings = settings
    app.state.metrics = metrics = Metrics()
    app.state.ready = False
    app.state.episode_workers = episode_workers
    app.state.session_ttl_s = session_ttl_s
    app.state.max_sessions = max_sessions
    install_error_handlers(app)
    for router in ROUTERS:
        app.include_router(router)
    app.include_router(system.router)
    app.include_router(console.router)  # the web console at / (uses the /v1 API only)
    document_api_keys(app)
    # Added last = outermost: keys are checked and the size limit answers before anything
    # reads the body, and the latency histogram includes everything.
    if act_fast_path:
        app.add_middleware(ActFastPath)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(APIKeyMiddleware, settings=settings)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    return app
