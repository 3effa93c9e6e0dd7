"""The service's domain, usable without the web layer (nothing here imports FastAPI).

- :mod:`~hybrid_agent.serving.executors`: the models served (:func:`register_models`) and which
  executor acts for a request (:class:`ExecutorCache`, :class:`ResolvedModel`, :class:`ModelError`);
- :mod:`~hybrid_agent.serving.agents`: the agent a served episode or session plays with;
- :mod:`~hybrid_agent.serving.episodes`: :class:`EpisodeRunner` plays requested episodes
  (agent + env + video) on threads and stores them;
- :mod:`~hybrid_agent.serving.sessions`: :class:`SessionManager`, stepping sessions kept in
  memory between requests;
- :mod:`~hybrid_agent.serving.acting`: how an act or step takes its session's lock, inline or
  through the act batcher (:mod:`~hybrid_agent.serving.batching`);
- :mod:`~hybrid_agent.serving.runtime`: :class:`ServiceRuntime`, the service's background work
  (store, lease, recovery, runner, sessions, act batcher, job supervisor) started and stopped
  as one.

``api/`` puts HTTP on top of these: routers, schemas, errors, middleware and the console.
"""

from hybrid_agent.serving.agents import SERVING_MODE, close_agent, served_agent, served_cadence
from hybrid_agent.serving.episodes import EpisodeRequest, EpisodeRunner, NotRunHereError
from hybrid_agent.serving.executors import (
    ExecutorCache,
    ModelError,
    ResolvedModel,
    register_models,
)
from hybrid_agent.serving.runtime import ServiceRuntime
from hybrid_agent.serving.sessions import (
    MAX_HISTORY,
    ActInput,
    EpisodeOverError,
    InvalidFeaturesError,
    Session,
    SessionLimitError,
    SessionManager,
    StepOutcome,
)

__all__ = [
    "MAX_HISTORY",
    "SERVING_MODE",
    "ActInput",
    "EpisodeOverError",
    "EpisodeRequest",
    "EpisodeRunner",
    "ExecutorCache",
    "InvalidFeaturesError",
    "ModelError",
    "NotRunHereError",
    "ResolvedModel",
    "ServiceRuntime",
    "Session",
    "SessionLimitError",
    "SessionManager",
    "StepOutcome",
    "close_agent",
    "register_models",
    "served_agent",
    "served_cadence",
]
