"""System routes: liveness, readiness, Prometheus metrics. Not behind API keys."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import text

from api.deps import MetricsDep
from api.errors import ProblemError
from api.schemas import Health
from hybrid_agent.store.artifacts import free_bytes

router = APIRouter(tags=["system"])


@router.get("/livez", name="livez", response_model=Health, response_model_exclude_none=True)
async def livez() -> Health:
    """The process is up and serving HTTP."""
    return Health(status="ok")


@router.get(
    "/readyz",
    name="readyz",
    response_model=Health,
    response_model_exclude_none=True,
    responses={
        503: {"description": "Not ready: startup unfinished, database unreachable or low disk."}
    },
)
def readyz(request: Request) -> Health:
    """Startup finished, the database answers and the data directory has at least
    ``min_free_bytes`` free; ``skipped_models`` lists the models that are not served (the
    others are)."""
    store = getattr(request.app.state, "store", None)
    if store is None or not getattr(request.app.state, "ready", False):
        raise ProblemError(503, "the service is starting up", kind="not-ready")
    try:
        with store.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as e:
        raise ProblemError(
            503, f"database unreachable: {type(e).__name__}", kind="not-ready"
        ) from None
    settings = request.app.state.settings
    free = free_bytes(settings.data_dir)
    if free < settings.min_free_bytes:
        raise ProblemError(
            503,
            f"low disk: {free:,} bytes free under the data directory, less than "
            f"min_free_bytes ({settings.min_free_bytes:,})",
            kind="low-disk",
        )
    skipped = list(getattr(request.app.state, "models_skipped", []))
    executors = getattr(request.app.state, "executors", None)
    if executors is not None:
        skipped += [f"{name}: {reason}" for name, reason in sorted(executors.broken.items())]
    return Health(status="ok", skipped_models=skipped or None)


@router.get("/metrics", name="metrics", response_class=Response)
async def metrics(m: MetricsDep) -> Response:
    """Prometheus text format: request latency, act latency, planner calls by outcome."""
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
