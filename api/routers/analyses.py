"""``/v1/analyses``: failure-analysis reports over stored episodes, as JSON, Markdown or HTML.

``POST`` analyses episodes (by id, or the newest ``last`` of a model / env) against an optional
baseline with the rules or the LLM planner and answers 201 with the report. ``GET /{id}`` gives
the report as JSON, or Markdown / HTML chosen by ``?format=md|html`` or the ``Accept`` header.
The routes are plain ``def``: digesting and plotting run in the thread pool, not the event loop.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, FastAPI, Header, Query, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from api.deps import MetricsDep, SettingsDep, StoreDep
from api.errors import ProblemError, field_error, not_found, problem_responses
from api.params import LIST_DEFAULT, AnalysisId, ListLimit, Offset
from hybrid_agent.analysis.render_html import CSP, render_html
from hybrid_agent.analysis.render_markdown import render_markdown
from hybrid_agent.analysis.service import (
    AnalysisError,
    EpisodeSelection,
    planner_for,
    run_analysis,
)
from hybrid_agent.contracts import (
    EpisodeDigest,
    Finding,
    PlannerCall,
    PlannerKind,
    Report,
    Suggestion,
)
from hybrid_agent.store.analyses import AnalysisRepository

router = APIRouter(prefix="/v1/analyses", tags=["analyses"])

Format = Literal["json", "md", "html"]
MEDIA_TYPES: dict[Format, str] = {
    "json": "application/json",
    "md": "text/markdown; charset=utf-8",
    "html": "text/html; charset=utf-8",
}


class PlannerChoice(BaseModel):
    kind: PlannerKind | None = Field(None, description="`rules` or `llm`; default from settings.")


class AnalysisCreate(EpisodeSelection):
    """The episodes to analyse, an optional baseline to compare with, and the planner."""

    baseline: EpisodeSelection | None = Field(
        None, description="Episodes to compare with, e.g. a random agent's or another model's."
    )
    planner: PlannerChoice = Field(default_factory=PlannerChoice)


class AnalysisSummary(BaseModel):
    id: str
    created_at: datetime
    status: str
    env_id: str | None
    episode_ids: list[str]
    baseline_episode_ids: list[str]
    planner: str
    findings: int
    finding_kinds: list[str]


class AnalysisLinks(BaseModel):
    self: str
    markdown: str
    html: str


class AnalysisPublic(BaseModel):
    """A stored report: measured findings, the planner's suggestions and narrative, the digest."""

    id: str
    created_at: datetime
    episode_ids: list[str]
    baseline_episode_ids: list[str]
    findings: list[Finding]
    suggestions: list[Suggestion]
    narrative: str
    digest: EpisodeDigest
    planner_call: PlannerCall = Field(description="The analyze call: backend, outcome, latency.")
    plots: list[str] = Field(description="Plots drawn in the HTML report.")
    links: AnalysisLinks


class AnalysisList(BaseModel):
    items: list[AnalysisSummary]
    total: int
    limit: int
    offset: int


def _body(report: Report) -> dict[str, Any]:
    """The JSON of a stored report, as :class:`AnalysisPublic` describes it."""
    assert report.id is not None
    base = f"/v1/analyses/{report.id}"
    links = {"self": base, "markdown": f"{base}?format=md", "html": f"{base}?format=html"}
    return {**report.to_json(), "links": links}


@router.post(
    "",
    name="create_analysis",
    status_code=201,
    response_model=AnalysisPublic,
    responses=problem_responses(404, 409, 422),
)
def create_analysis(
    body: AnalysisCreate, store: StoreDep, settings: SettingsDep, metrics: MetricsDep
) -> JSONResponse:
    """Analyse episodes: measured findings, the planner's narrative and suggestions, plots."""
    selection = EpisodeSelection.model_validate(
        body.model_dump(include={"episode_ids", "model", "env_id", "last"})
    )
    try:
        with planner_for(settings, body.planner.kind) as planner:
            report = run_analysis(store, selection, planner=planner, baseline=body.baseline)
    except AnalysisError as e:
        kind = {404: "not-found", 409: "conflict"}.get(e.status, "validation-error")
        errors = [field_error(f"body.{e.field}", e.message)]
        raise ProblemError(e.status, str(e), kind=kind, errors=errors) from None
    metrics.count_planner_call(report.planner_call)  # counted like an episode's calls
    out = _body(report)
    return JSONResponse(out, status_code=201, headers={"Location": out["links"]["self"]})


@router.get("", name="list_analyses", response_model=AnalysisList, responses=problem_responses(422))
def list_analyses(
    store: StoreDep,
    limit: ListLimit = LIST_DEFAULT,
    offset: Offset = 0,
) -> AnalysisList:
    """Reports, newest first."""
    rows, total = AnalysisRepository(store).find(limit=limit, offset=offset)
    items = [
        AnalysisSummary(
            id=r.id,
            created_at=r.created_at,
            status=r.status,
            env_id=(r.digest or {}).get("env_id"),
            episode_ids=list(r.episode_ids),
            baseline_episode_ids=list(r.baseline_episode_ids),
            planner=r.planner,
            findings=len((r.analysis or {}).get("findings", [])),
            finding_kinds=[f["kind"] for f in (r.analysis or {}).get("findings", [])],
        )
        for r in rows
    ]
    return AnalysisList(items=items, total=total, limit=limit, offset=offset)


def negotiate(format: Format | None, accept: str | None) -> Format:
    """``?format=`` wins; otherwise the first of HTML / Markdown / JSON the Accept header names."""
    if format is not None:
        return format
    for part in (accept or "").split(","):
        media = part.split(";")[0].strip().lower()
        if media == "text/html":
            return "html"
        if media in ("text/markdown", "text/x-markdown"):
            return "md"
        if media in ("application/json", "*/*", "application/*"):
            return "json"
    return "json"


@router.get(
    "/{analysis_id}",
    name="get_analysis",
    response_model=AnalysisPublic,
    responses={
        200: {"content": {MEDIA_TYPES["md"]: {}, MEDIA_TYPES["html"]: {}}},
        **problem_responses(404, 422),
    },
)
def get_analysis(
    analysis_id: AnalysisId,
    store: StoreDep,
    format: Annotated[Format | None, Query(description="json (default), md or html.")] = None,
    accept: Annotated[str | None, Header()] = None,
) -> Response:
    """The report as JSON, Markdown or a self-contained HTML page with its plots."""
    report = AnalysisRepository(store).get(analysis_id)
    if report is None:
        raise not_found("analysis", analysis_id)
    chosen = negotiate(format, accept)
    headers = {"Vary": "Accept"}
    if chosen == "json":
        return JSONResponse(_body(report), headers=headers)
    if chosen == "md":
        return Response(render_markdown(report), media_type=MEDIA_TYPES["md"], headers=headers)
    headers["Content-Security-Policy"] = CSP
    return Response(render_html(report), media_type=MEDIA_TYPES["html"], headers=headers)


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """At startup, delete report directories whose row never got committed (a crash)."""
    AnalysisRepository(app.state.store).recover()
    yield
