"""The web console without a browser: routes, headers, assets, escaping, packaging, and the
rules its scripts keep (public API only, no HTML built from data)."""

from __future__ import annotations

import re
import tomllib
from html.parser import HTMLParser
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from api import console
from api.app import create_app
from hybrid_agent.config import get_settings

ROOT = Path(__file__).resolve().parent.parent
PAGES = [
    "/episodes",
    "/episodes/0123456789abcdef0123456789abcdef",
    "/run",
    "/jobs",
    "/jobs/new",
    "/jobs/0123456789abcdef0123456789abcdef",
    "/analyses",
    "/analyses/0123456789abcdef0123456789abcdef",
    "/models",
]
HOSTILE = '"><script>alert(1)</script><img src=x onerror=alert(2)>'


@pytest.fixture
def client(tmp_path: Path) -> TestClient:
    # No lifespan: the console's routes need nothing from app.state.
    return TestClient(
        create_app(get_settings(data_dir=tmp_path / "data", api_keys=["console-test-key-0001"]))
    )


class Page(HTMLParser):
    """Collects the tags, attributes and inline content a page has."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.inline_script = self.inline_style = False
        self._in: str | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))
        self._in = tag

    def handle_data(self, data: str) -> None:
        if self._in == "script" and data.strip():
            self.inline_script = True
        if self._in == "style":
            self.inline_style = True

    def handle_endtag(self, tag: str) -> None:
        self._in = None


def parse(html: str) -> Page:
    page = Page()
    page.feed(html)
    return page


@pytest.mark.parametrize("path", PAGES)
def test_console_pages_answer_with_a_strict_csp(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 200
    assert r.headers["content-type"] == "text/html; charset=utf-8"
    csp = r.headers["content-security-policy"]
    assert csp == console.CSP
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["script-src"] == "'self'" and directives["style-src"] == "'self'"
    assert directives["object-src"] == "'none'" and directives["base-uri"] == "'none'"
    assert "unsafe" not in csp and "http" not in csp
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["cache-control"] == "no-store"
    page = parse(r.text)
    assert not page.inline_script and not page.inline_style
    for tag, attrs in page.tags:
        assert "style" not in attrs, tag
        assert not [a for a in attrs if a.startswith("on")], (tag, attrs)
        if tag == "script":
            assert attrs["src"].startswith("/static/")
        for url_attr in ("src", "href"):
            value = attrs.get(url_attr) or ""
            assert not value.startswith(("http:", "https:", "//")), value  # nothing external
    # Every asset a page names is served with its versioned URL.
    for tag, attrs in page.tags:
        url = attrs.get("src") if tag == "script" else attrs.get("href") if tag == "link" else None
        if url and url.startswith("/static/"):
            asset = client.get(url)
            assert asset.status_code == 200, url
            assert asset.headers["cache-control"] == "public, max-age=31536000, immutable"


def test_home_redirects_to_episodes_and_console_is_open_while_the_api_needs_a_key(
    client: TestClient,
) -> None:
    r = client.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/episodes"
    assert client.get("/episodes").status_code == 200  # no key needed for the shell
    assert client.get("/v1/models").status_code == 401  # the data still is behind the key
    assert "/episodes" not in client.get("/openapi.json").json()["paths"]


@pytest.mark.parametrize(
    ("name", "media_type"),
    [
        ("core.js", "text/javascript; charset=utf-8"),
        ("episode.js", "text/javascript; charset=utf-8"),
        ("console.css", "text/css; charset=utf-8"),
        ("favicon.svg", "image/svg+xml"),
    ],
)
def test_static_assets_have_their_content_types(
    client: TestClient, name: str, media_type: str
) -> None:
    r = client.get(f"/static/{name}")
    assert r.status_code == 200 and r.headers["content-type"] == media_type
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["cache-control"] == "no-cache"  # unversioned URL: revalidate
    assert r.content == (console.STATIC_DIR / name).read_bytes()
    again = client.get(f"/static/{name}", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""


@pytest.mark.parametrize(
    "path", ["/static/nope.js", "/static/..%2F__init__.py", "/static/%2e%2e%2fapp.py", "/static/"]
)
def test_unknown_assets_are_404_and_no_path_reaches_the_disk(client: TestClient, path: str) -> None:
    r = client.get(path)
    # With keys configured a path outside the console's exact shapes is denied (401) before
    # routing; either way nothing is read from the disk.
    assert r.status_code in (401, 404)
    assert r.headers["content-type"] == "application/problem+json"


def test_templates_escape_what_they_are_given(client: TestClient) -> None:
    r = client.get("/episodes/" + HOSTILE.replace("/", "%2F"))
    # Not an id: denied before routing when keys are set; rendered as text would be inert.
    assert r.status_code in (200, 401, 404)
    html = console.render("episode.html", page="episode", title=HOSTILE, item_id=HOSTILE).body
    text = bytes(html).decode()
    assert "<script>alert" not in text and "<img src=x" not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    body = next(attrs for tag, attrs in parse(text).tags if tag == "body")
    assert body["data-id"] == HOSTILE  # the attribute holds exactly the string, as data
    title = re.search(r"<title>(.*?)</title>", text, re.S)
    assert title is not None and "<" not in title.group(1)


def test_package_data_ships_every_template_and_asset() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["api.console"]
    base = console.HERE
    shipped = {p for pattern in patterns for p in base.glob(pattern) if p.is_file()}
    files = {p for p in base.rglob("*") if p.is_file() and "__pycache__" not in p.parts}
    assert files - {base / "__init__.py"} == shipped
    assert any(d.startswith("jinja2") for d in pyproject["project"]["dependencies"])


SCRIPTS = sorted(console.STATIC_DIR.glob("*.js"))


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.name for s in SCRIPTS])
def test_scripts_build_the_dom_from_text_and_call_only_the_public_api(script: Path) -> None:
    source = script.read_text()
    for banned in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval("):
        assert banned not in source, f"{script.name} uses {banned}"
    assert "new Function" not in source and 'setAttribute("style"' not in source
    without_svg_ns = source.replace('"http://www.w3.org/2000/svg"', "")
    assert not re.search(r"https?://", without_svg_ns), "no absolute URLs: same origin only"
    # Every API path the console requests is a public /v1 route of the app.
    paths = set(re.findall(r"[`\"'](/v1/[a-z-]+)", source))
    public = set(create_app(get_settings()).openapi()["paths"])  # the documented API
    for path in paths:
        assert any(p == path or p.startswith(path + "/") for p in public), path


def test_console_html_asks_for_the_key_the_way_auth_expects() -> None:
    core = (console.STATIC_DIR / "core.js").read_text()
    from api.auth import API_KEY_HEADER

    assert f'KEY_HEADER = "{API_KEY_HEADER}"' in core
    assert "sessionStorage" in core and "localStorage" not in core


def test_every_console_route_is_one_of_the_paths_served_without_a_key() -> None:
    sample = {"{episode_id}": "0" * 32, "{job_id}": "a" * 32, "{analysis_id}": "f" * 32}
    paths = [r.path for r in console.router.routes]  # type: ignore[attr-defined]
    assert len(paths) >= 10
    for path in paths:
        for field, value in sample.items():
            path = path.replace(field, value)
        path = path.replace("{name}", "console.css")
        assert console.CONSOLE_PATHS.fullmatch(path), path
    for denied in ("/v1/models", "/episodes/x", "/static/../app.py", "/jobs/new/x"):
        assert not console.CONSOLE_PATHS.fullmatch(denied), denied
