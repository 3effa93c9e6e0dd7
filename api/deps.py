"""Annotated dependencies: what a route needs, taken from ``app.state`` (set by the lifespan).

Routers declare parameters like ``store: StoreDep``; tests and other routers reuse these
aliases instead of reaching into ``app.state`` themselves.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from api.metrics import Metrics
from hybrid_agent.config import Settings
from hybrid_agent.serving import EpisodeRunner, ExecutorCache, SessionManager
from hybrid_agent.store import EpisodeRepository, ModelRegistry, Store


async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_store(request: Request) -> Store:
    store: Store = request.app.state.store
    return store


async def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def get_models(request: Request) -> ModelRegistry:
    return ModelRegistry(request.app.state.store)


async def get_episodes(request: Request) -> EpisodeRepository:
    return EpisodeRepository(request.app.state.store)


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ModelsDep = Annotated[ModelRegistry, Depends(get_models)]
EpisodesDep = Annotated[EpisodeRepository, Depends(get_episodes)]


async def get_runner(request: Request) -> EpisodeRunner:
    runner: EpisodeRunner = request.app.state.runner
    return runner


async def get_executors(request: Request) -> ExecutorCache:
    executors: ExecutorCache = request.app.state.executors
    return executors


RunnerDep = Annotated[EpisodeRunner, Depends(get_runner)]
ExecutorsDep = Annotated[ExecutorCache, Depends(get_executors)]


async def get_sessions(request: Request) -> SessionManager:
    sessions: SessionManager = request.app.state.sessions
    return sessions


SessionsDep = Annotated[SessionManager, Depends(get_sessions)]
