"""Analyses over stored episodes: select them, build the report, store it.

Used by ``POST /v1/analyses`` and by ``hybrid-agent analyze``. Errors say which request field is
at fault (``field``), so the API can answer with a problem naming it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from pydantic import BaseModel, ConfigDict, Field, model_validator

from hybrid_agent.analysis.detectors import DEFAULT_THRESHOLDS, Thresholds
from hybrid_agent.analysis.digest import same_env
from hybrid_agent.analysis.render_markdown import render_markdown
from hybrid_agent.analysis.report import build_report
from hybrid_agent.config import Settings
from hybrid_agent.contracts import EpisodeRecord, Planner, Report
from hybrid_agent.planner.factory import make_planner
from hybrid_agent.store.analyses import AnalysisRepository
from hybrid_agent.store.db import Store
from hybrid_agent.store.episodes import EpisodeRepository

MAX_EPISODES = 100


class EpisodeSelection(BaseModel):
    """Episodes by id, or the newest ``last`` finished episodes of a model and/or env."""

    model_config = ConfigDict(extra="forbid")

    episode_ids: list[str] | None = Field(
        None, min_length=1, max_length=MAX_EPISODES, description="Episodes to analyse, by id."
    )
    model: str | None = Field(None, max_length=128, description="Newest episodes of this model.")
    env_id: str | None = Field(None, max_length=128, description="Newest episodes of this env.")
    last: int = Field(10, ge=1, le=MAX_EPISODES, description="How many, with model/env_id.")

    @model_validator(mode="after")
    def _one_way(self) -> EpisodeSelection:
        by_id, by_filter = self.episode_ids is not None, bool(self.model or self.env_id)
        if by_id == by_filter:
            raise ValueError("give either `episode_ids` or `model`/`env_id` (with `last`)")
        if by_id and len(set(self.episode_ids or [])) != len(self.episode_ids or []):
            raise ValueError("`episode_ids` has duplicates")
        return self


class AnalysisError(Exception):
    """A request that can't be analysed; ``field`` is the request field at fault."""

    status = 422

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class EpisodeNotFound(AnalysisError):
    status = 404


class EpisodeNotFinished(AnalysisError):
    status = 409


def load_selection(
    episodes: EpisodeRepository, selection: EpisodeSelection, prefix: str = ""
) -> tuple[list[str], list[EpisodeRecord]]:
    """The selected episodes' ids and records; error fields start with ``prefix``."""

    def where(*parts: object) -> str:
        return ".".join(str(p) for p in (prefix, *parts) if p != "")

    if selection.episode_ids is not None:
        ids = list(selection.episode_ids)
    else:
        rows, _ = episodes.find(
            model=selection.model,
            env_id=selection.env_id,
            status="succeeded",
            limit=selection.last,
        )
        ids = [r.id for r in rows]
        if not ids:
            filters = (("model", selection.model), ("env_id", selection.env_id))
            given = [(k, v) for k, v in filters if v]
            wanted = " and ".join(f"{k}={v!r}" for k, v in given)
            raise EpisodeNotFound(where(given[0][0]), f"no finished episodes with {wanted}")
    records = []
    for i, episode_id in enumerate(ids):
        field = where("episode_ids", i) if selection.episode_ids is not None else where("last")
        try:
            records.append(episodes.load_record(episode_id))
        except KeyError:
            raise EpisodeNotFound(field, f"episode {episode_id!r} does not exist") from None
        except LookupError as e:  # exists but has no arrays: queued, running or failed
            raise EpisodeNotFinished(field, str(e)) from None
    return ids, records


def run_analysis(
    store: Store,
    selection: EpisodeSelection,
    *,
    planner: Planner,
    baseline: EpisodeSelection | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> Report:
    """Analyse the selected episodes against an optional baseline and store the report."""
    episodes = EpisodeRepository(store)
    ids, records = load_selection(episodes, selection)
    base_ids: list[str] = []
    base_records: list[EpisodeRecord] = []
    if baseline is not None:
        base_ids, base_records = load_selection(episodes, baseline, "baseline")
    try:
        env_id = same_env(records, "episode_ids")
        if base_records and same_env(base_records, "baseline") != env_id:
            raise ValueError(f"baseline: episodes are not from {env_id}")
    except ValueError as e:
        field, _, message = str(e).partition(": ")
        raise AnalysisError(field, message) from None
    report = build_report(
        records,
        planner=planner,
        episode_ids=ids,
        baseline=base_records or None,
        baseline_ids=base_ids,
        thresholds=thresholds,
    )
    return AnalysisRepository(store).save(report, markdown=render_markdown)


@contextmanager
def planner_for(settings: Settings, kind: str | None = None) -> Iterator[Planner]:
    """The planner ``kind`` (default from settings) with its reply cache; closed afterwards."""
    planner = make_planner(settings.planner, kind=kind, cache_dir=settings.planner_cache_dir)
    try:
        yield planner
    finally:
        close = getattr(planner, "close", None)  # the LLM planner holds an HTTP client
        if callable(close):
            close()
