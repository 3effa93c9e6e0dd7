"""The model registry: named executor checkpoints that episodes, sessions and skills use.

A model is a checkpoint directory (``model.safetensors`` + ``meta.json``). The service
registers the shipped CartPole executor and every checkpoint directory under
``settings.models_dir`` at startup; training jobs register what they produce. Only
``meta.json`` (plain JSON) is read here; weights are loaded by the executor package.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from hybrid_agent.contracts.checkpoint import META_FILE
from hybrid_agent.store.db import Store
from hybrid_agent.store.rows import ModelRow, matchable, utcnow

MODEL_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,128}$")
SHIPPED_MODELS_DIR = Path(__file__).resolve().parent.parent / "assets" / "models"
SOURCES = ("shipped", "models_dir", "job")
MAX_META_BYTES = 1_000_000


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def read_meta(path: Path) -> dict[str, Any]:
    """The ``meta.json`` of a checkpoint directory, as a dict (``ValueError`` if unusable)."""
    meta_file = path / META_FILE
    try:
        if meta_file.stat().st_size > MAX_META_BYTES:
            raise ValueError(f"larger than {MAX_META_BYTES} bytes")
        meta = json.loads(meta_file.read_bytes(), parse_constant=_no_constant)
    except (OSError, ValueError, RecursionError) as e:
        reason = "nested too deeply" if isinstance(e, RecursionError) else str(e)
        raise ValueError(f"{meta_file}: unreadable checkpoint metadata: {reason}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("env_id"), str):
        raise ValueError(f"{meta_file}: metadata must be an object with a string `env_id`")
    if not isinstance(meta.get("metrics") or {}, dict):
        raise ValueError(f"{meta_file}: `metrics` must be an object")
    if not (path / "model.safetensors").is_file():
        raise ValueError(f"{path}: no model.safetensors")
    return meta


class ModelRegistry:
    def __init__(self, store: Store) -> None:
        self.store = store

    def register(
        self,
        *,
        name: str,
        path: Path,
        source: str,
        meta: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
        lineage: dict[str, Any] | None = None,
    ) -> ModelRow:
        """Insert or update the model ``name`` (its ``meta.json`` is read when ``meta`` is None).

        ``metrics`` defaults to the metadata's ``metrics``; ``lineage`` (job id, config,
        curriculum, reward spec...) is kept as given, else taken from the metadata's
        ``lineage`` when it has one (a shipped model says how it was trained).
        """
        if not MODEL_NAME.fullmatch(name):
            raise ValueError(f"model name {name!r} must match {MODEL_NAME.pattern}")
        if source not in SOURCES:
            raise ValueError(f"source {source!r} is not one of {SOURCES}")
        path = path.resolve()
        meta = read_meta(path) if meta is None else meta
        if lineage is None and meta.get("lineage"):
            lineage = dict(meta["lineage"])
        values = {
            "path": str(path),
            "env_id": str(meta["env_id"]),
            "source": source,
            "meta": meta,
            "metrics": metrics if metrics is not None else dict(meta.get("metrics") or {}),
        }
        try:
            return self._upsert(name, values, lineage)
        except IntegrityError:
            # Instances starting at once on one database register the same models: the loser
            # of the insert race hits the unique name, and its second try updates the row.
            return self._upsert(name, values, lineage)

    def _upsert(
        self, name: str, values: dict[str, Any], lineage: dict[str, Any] | None
    ) -> ModelRow:
        with self.store.begin() as s:
            row = s.scalar(select(ModelRow).where(ModelRow.name == name))
            if row is None:
                row = ModelRow(name=name, lineage=lineage or {}, **values)
                s.add(row)
            else:
                for key, value in values.items():
                    setattr(row, key, value)
                if lineage is not None:
                    row.lineage = lineage
                row.updated_at = utcnow()
        return row

    def sync_directory(self, directory: Path, *, source: str) -> tuple[list[str], list[str]]:
        """Register every checkpoint directory directly under ``directory`` by its name.

        Returns the names registered and the problems with directories that were skipped: one
        bad directory never keeps the others (or the service) from starting.
        """
        registered: list[str] = []
        problems: list[str] = []
        if not directory.is_dir():
            return registered, problems
        for path in sorted(p for p in directory.iterdir() if p.is_dir()):
            try:
                self.register(name=path.name, path=path, source=source)
            except (ValueError, TypeError, RecursionError, OSError) as e:
                problems.append(f"{path.name}: {e}")
            else:
                registered.append(path.name)
        return registered, problems

    def replace_conflict(
        self, name: str, env_id: str, *, replace: bool, job_id: str | None = None
    ) -> str | None:
        """Why a job may not register its model as ``name`` (None: it may).

        A new name is free. An existing one may be replaced only by a job's model for the same
        env, and only when asked (``replace``) — or by the job that registered it (a resumed
        job registering again). Shipped and ``models_dir`` models are never replaced: they
        are registered from their directories again at every start.
        """
        row = self.get(name)
        if row is None:
            return None
        if job_id is not None and row.source == "job" and row.lineage.get("job_id") == job_id:
            return None
        if row.source != "job":
            return (
                f"model {name!r} is a {row.source} model (registered from disk at every start); "
                "choose another model_name"
            )
        if row.env_id != env_id:
            return (
                f"model {name!r} is a {row.env_id} model, not {env_id}; choose another model_name"
            )
        if not replace:
            return (
                f"model {name!r} already exists; set replace_model: true to replace it, or "
                "choose another model_name"
            )
        return None

    def get(self, name: str) -> ModelRow | None:
        if not matchable(name):
            return None
        with self.store.read() as s:
            return s.scalar(select(ModelRow).where(ModelRow.name == name))

    def find(self, *, env_id: str | None = None) -> list[ModelRow]:
        return self.find_page(env_id=env_id, limit=None, offset=0)[0]

    def find_page(
        self, *, env_id: str | None = None, limit: int | None, offset: int
    ) -> tuple[list[ModelRow], int]:
        """Models by name (of ``env_id`` only, when given): one page and how many in all."""
        if not matchable(env_id):
            return [], 0
        query = select(ModelRow).order_by(ModelRow.name)
        if env_id is not None:
            query = query.where(ModelRow.env_id == env_id)
        return self.store.page(query, limit=limit, offset=offset)

    def default_for(self, env_id: str) -> ModelRow | None:
        """The model an episode or session uses when none is named: shipped first, then newest."""
        rows = self.find(env_id=env_id)
        if not rows:
            return None
        return min(rows, key=lambda r: (r.source != "shipped", -r.updated_at.timestamp()))
