"""``/v1/models``: the registry of executors (shipped, under models_dir, trained by jobs)."""

from __future__ import annotations

from fastapi import APIRouter, Query

from api.deps import ModelsDep
from api.errors import not_found
from api.params import LIST_DEFAULT, ListLimit, ModelName, Offset
from api.schemas import ModelList, ModelPublic

router = APIRouter(prefix="/v1/models", tags=["models"])


@router.get("", name="list_models", response_model=ModelList)
def list_models(
    models: ModelsDep,
    env_id: str | None = Query(None, description="Only models for this env."),
    limit: ListLimit = LIST_DEFAULT,
    offset: Offset = 0,
) -> ModelList:
    """The registered executors by name, with their metadata and metrics."""
    rows, total = models.find_page(env_id=env_id, limit=limit, offset=offset)
    return ModelList(
        items=[ModelPublic.from_row(r) for r in rows], total=total, limit=limit, offset=offset
    )


@router.get("/{name}", name="get_model", response_model=ModelPublic)
def get_model(name: ModelName, models: ModelsDep) -> ModelPublic:
    row = models.get(name)
    if row is None:
        raise not_found("model", name)
    return ModelPublic.from_row(row)
