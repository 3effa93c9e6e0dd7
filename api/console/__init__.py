"""The web console: HTML shell pages at ``/`` and their static assets under ``/static/``.

The pages are small server-rendered shells (Jinja2, autoescaped); the browser fills them with
vanilla JavaScript that calls the public ``/v1`` API only, exactly as any other client would
(with ``X-API-Key`` from ``sessionStorage`` when the service has keys). Plots are SVG drawn in
the browser from the API's JSON. Every console response carries a strict
Content-Security-Policy: no inline script or style, nothing from another origin.

The router is thin on purpose: it renders templates and serves the files shipped in
``api/console/static`` (a fixed set, read at import, so no path from a request reaches the
file system).
"""

from __future__ import annotations

import hashlib
import mimetypes
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from jinja2 import Environment, FileSystemLoader, select_autoescape

import hybrid_agent
from api.errors import not_found

HERE = Path(__file__).parent
STATIC_DIR = HERE / "static"
TEMPLATE_DIR = HERE / "templates"
STATIC_PREFIX = "/static/"
# The exact paths of this router's pages and assets. They are data-free shells (they ask for an
# API key and send it with every /v1 call they make), so api.auth serves them without a key;
# ids are 32 hex digits and assets plain file names, anything else stays denied by default.
# tests/test_console.py checks every route below matches.
CONSOLE_PATHS = re.compile(
    r"/(|episodes|episodes/[0-9a-f]{32}|run|jobs|jobs/new|jobs/[0-9a-f]{32}|analyses"
    r"|analyses/[0-9a-f]{32}|models|static/[A-Za-z0-9_.-]{1,64})"
)

CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "media-src 'self' blob:; connect-src 'self'; frame-src 'self'; object-src 'none'; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'self'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "Cross-Origin-Opener-Policy": "same-origin",
}
CONTENT_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}


@dataclass(frozen=True)
class Asset:
    body: bytes
    media_type: str
    version: str  # content hash: asset URLs carry it, so they can be cached for good


def _load_assets() -> dict[str, Asset]:
    assets = {}
    for path in sorted(STATIC_DIR.iterdir()):
        if path.is_file() and not path.name.startswith("."):
            body = path.read_bytes()
            media = CONTENT_TYPES.get(path.suffix) or (
                mimetypes.guess_type(path.name)[0] or "application/octet-stream"
            )
            assets[path.name] = Asset(body, media, hashlib.sha256(body).hexdigest()[:12])
    return assets


ASSETS = _load_assets()
_env = Environment(
    loader=FileSystemLoader(TEMPLATE_DIR),
    autoescape=select_autoescape(default=True, default_for_string=True),
    trim_blocks=True,
    lstrip_blocks=True,
)


def asset_url(name: str) -> str:
    return f"{STATIC_PREFIX}{name}?v={ASSETS[name].version}"


_env.globals["asset"] = asset_url
_env.globals["version"] = hybrid_agent.__version__

NAV = [
    ("episodes", "/episodes", "Episodes"),
    ("run", "/run", "Run an episode"),
    ("jobs", "/jobs", "Jobs"),
    ("analyses", "/analyses", "Analyses"),
    ("models", "/models", "Models"),
]

router = APIRouter(include_in_schema=False)


def render(template: str, *, page: str, title: str, **context: Any) -> HTMLResponse:
    """A console page: the template with ``page`` (what the scripts fill in) and ``title``."""
    html = _env.get_template(template).render(page=page, title=title, nav=NAV, **context)
    headers = {**SECURITY_HEADERS, "Cache-Control": "no-store"}
    return HTMLResponse(html, headers=headers)


@router.get("/", name="console_home")
def home() -> RedirectResponse:
    return RedirectResponse("/episodes", status_code=307, headers=SECURITY_HEADERS)


@router.get("/episodes", name="console_episodes")
def episodes_page() -> HTMLResponse:
    return render("episodes.html", page="episodes", title="Episodes")


@router.get("/episodes/{episode_id}", name="console_episode")
def episode_page(episode_id: str) -> HTMLResponse:
    return render("episode.html", page="episode", title="Episode", item_id=episode_id)


@router.get("/run", name="console_run")
def run_page() -> HTMLResponse:
    return render("run.html", page="run", title="Run an episode")


@router.get("/jobs", name="console_jobs")
def jobs_page() -> HTMLResponse:
    return render("jobs.html", page="jobs", title="Jobs")


@router.get("/jobs/new", name="console_job_new")
def job_new_page() -> HTMLResponse:
    return render("job_new.html", page="job_new", title="Start a job")


@router.get("/jobs/{job_id}", name="console_job")
def job_page(job_id: str) -> HTMLResponse:
    return render("job.html", page="job", title="Job", item_id=job_id)


@router.get("/analyses", name="console_analyses")
def analyses_page() -> HTMLResponse:
    return render("analyses.html", page="analyses", title="Analyses")


@router.get("/analyses/{analysis_id}", name="console_analysis")
def analysis_page(analysis_id: str) -> HTMLResponse:
    return render("analysis.html", page="analysis", title="Analysis", item_id=analysis_id)


@router.get("/models", name="console_models")
def models_page() -> HTMLResponse:
    return render("models.html", page="models", title="Models")


@router.get(STATIC_PREFIX + "{name}", name="console_static")
def static_asset(name: str, request: Request) -> Response:
    asset = ASSETS.get(name)
    if asset is None:
        raise not_found("console asset", name)
    versioned = request.query_params.get("v") == asset.version
    cache = "public, max-age=31536000, immutable" if versioned else "no-cache"
    etag = f'"{asset.version}"'
    headers = {"Cache-Control": cache, "ETag": etag, "X-Content-Type-Options": "nosniff"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(asset.body, media_type=asset.media_type, headers=headers)
