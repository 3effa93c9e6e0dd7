"""The app factory: ``create_app(settings)`` builds the FastAPI app with its lifespan.

The lifespan opens the store (running migrations), takes this instance's lease, marks episodes
a previous run left behind as failed and deletes orphaned artifacts, registers the shipped and
``models_dir`` executors, starts the episode runner (a thread pool: episodes never run on the
event loop) and the session manager, then enters the hooks listed in ``api.routers.LIFESPANS``.
While it runs it renews the lease and fails the episodes of instances whose lease ran out.
"""

from __future__ import annotations

import asyncio
import gc
import logging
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
from hybrid_agent.executor.batching import ActBatcher
from hybrid_agent.serving import EpisodeRunner, ExecutorCache, SessionManager, register_models
from hybrid_agent.store import (
    EpisodeRepository,
    InstanceRepository,
    ModelRegistry,
    Store,
    open_store,
)
from hybrid_agent.store.episodes import new_owner
from hybrid_agent.store.errors import describe, unavailable

log = logging.getLogger(__name__)
VIDEO_PINBALL = "ALE/VideoPinball-v5"


def _operation_id(route: APIRoute) -> str:
    # Stable operation ids for generated clients: the route's name (unique per app).
    return route.name


async def _keep_lease(store: Store, owner: str, lease_s: float, runner: EpisodeRunner) -> None:
    """Renew this instance's lease, fail the episodes of instances whose lease ran out
    (another host's, or one killed without its shutdown: store/instances.py), and this
    instance's own episodes that none of its workers holds any more (``runner.sweep``)."""
    instances, episodes = InstanceRepository(store), EpisodeRepository(store)
    while True:
        await asyncio.sleep(lease_s / 3)
        try:
            await asyncio.to_thread(instances.beat, owner)
            failed = await asyncio.to_thread(episodes.fail_abandoned, owner=owner, lease_s=lease_s)
            if failed:
                log.info("%d episodes of instances whose lease expired failed", failed)
            await asyncio.to_thread(instances.forget_expired, lease_s=lease_s)
            await asyncio.to_thread(runner.sweep)
        except Exception as e:  # a passing database error must not end the lease for good
            if unavailable(e):  # one line per renewal, not a traceback
                log.warning("renewing the instance lease: store unavailable (%s)", describe(e))
            else:
                log.exception("renewing the instance lease failed")


async def _expire_sessions(sessions: SessionManager, metrics: Metrics) -> None:
    while True:
        await asyncio.sleep(min(30.0, sessions.ttl_s / 2))
        if sessions.expire():
            metrics.sessions_open.set(len(sessions))


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    if settings.torch_threads is not None:
        import torch

        torch.set_num_threads(settings.torch_threads)
    store = open_store(settings)
    app.state.store = store
    owner = new_owner()
    InstanceRepository(store).beat(owner)
    failed, removed = EpisodeRepository(store).recover(
        owner=owner, lease_s=settings.instance_lease_s
    )
    if failed or removed:
        log.info("recovered: %d interrupted episodes failed, orphans removed: %s", failed, removed)
    registry = ModelRegistry(store)
    names, app.state.models_skipped = register_models(registry, settings)
    log.info("executors registered: %s", ", ".join(names) or "none")
    if registry.default_for(VIDEO_PINBALL) is None:
        log.info(
            "no %s executor is registered: its episodes and sessions use an untrained one "
            "(reported as untrained: true)",
            VIDEO_PINBALL,
        )
    app.state.executors = executors = ExecutorCache(registry)
    metrics: Metrics = app.state.metrics
    app.state.runner = runner = EpisodeRunner(
        store=store,
        settings=settings,
        executors=executors,
        owner=owner,
        workers=app.state.episode_workers,
        on_call=metrics.count_planner_call,
        on_finished=metrics.count_episode,
    )
    app.state.sessions = sessions = SessionManager(
        settings=settings, ttl_s=app.state.session_ttl_s, max_sessions=app.state.max_sessions
    )
    app.state.act_batcher = batcher = (
        ActBatcher(
            max_batch=settings.act_batch_max,
            window_s=settings.act_batch_window_ms / 1000.0,
            max_queue=settings.act_batch_queue,
            alone_s=settings.act_batch_alone_ms / 1000.0,
            on_batch=lambda size, _seconds: metrics.act_batch_size.observe(size),
        )
        if settings.act_batch_max > 1
        else None
    )
    expiry = asyncio.create_task(_expire_sessions(sessions, app.state.metrics))
    lease = asyncio.create_task(_keep_lease(store, owner, settings.instance_lease_s, runner))
    try:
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
        expiry.cancel()
        lease.cancel()
        sessions.close_all()
        if batcher is not None:
            await asyncio.to_thread(batcher.close)
        await asyncio.to_thread(runner.stop)
        await asyncio.to_thread(InstanceRepository(store).leave, owner)
        store.close()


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
