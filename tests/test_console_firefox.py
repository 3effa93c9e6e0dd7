"""The web console in headless Firefox (Debian's ``firefox-esr``, driven over Marionette, no
geckodriver): the episodes list, a CartPole and a Video Pinball episode page (plots, strategy
bands, the GIF on its canvas, scrubbing), the jobs list and the models page, at 1280x800 and at
390 px wide. Every page must render its data with no script error and no CSP violation, and
its screenshot must not be blank. Skipped, naming the install command, without Firefox.

``CONSOLE_SCREENSHOTS=1`` writes ``docs/console/firefox-episode.png``.
"""

from __future__ import annotations

import base64
import io
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from firefox_marionette import Firefox, MarionetteError, find_firefox
from PIL import Image
from server_fixture import LiveServer, run_server, server_settings_for, wait_episode

from hybrid_agent.store import open_store
from hybrid_agent.store.jobs import JobRepository

INSTALL = "apt-get update && apt-get install -y firefox-esr  (or: make firefox)"
WAIT_S = 120.0  # generous: waits end as soon as the condition holds
SHOT = Path(__file__).resolve().parent.parent / "docs" / "console" / "firefox-episode.png"
SIZES = ((1280, 800), (390, 844))

# Installed right after each navigation: what the page reports from then on. Errors raised
# before (while the page's scripts first ran) reach the console service, watched from chrome.
COLLECT = """
if (window.__ffErrors) return true;
const errors = window.__ffErrors = [];
addEventListener("securitypolicyviolation", (e) =>
  errors.push(`CSP ${e.violatedDirective}: ${e.blockedURI}`));
addEventListener("error", (e) =>
  errors.push(`error: ${e.message || e.target.src || e.target.href}`), true);
addEventListener("unhandledrejection", (e) => errors.push(`unhandled rejection: ${e.reason}`));
const origError = console.error;
console.error = (...args) => { errors.push(`console.error: ${args.join(" ")}`);
  origError.apply(console, args); };
return true;
"""
# Every load of the page (documents, scripts, styles, images, API calls) that got an HTTP error.
FAILED_LOADS = """
return performance.getEntriesByType("resource").concat(performance.getEntriesByType("navigation"))
  .filter((e) => e.responseStatus >= 400).map((e) => `${e.responseStatus} ${e.name}`);
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    if find_firefox() is None:
        pytest.skip(f"firefox-esr (or firefox) is not installed; install it with: {INSTALL}")
    settings = server_settings_for(tmp_path_factory.mktemp("console-firefox"))
    with run_server(settings) as live:
        yield live


@pytest.fixture(scope="module")
def episodes(server: LiveServer) -> dict[str, Any]:
    """A short CartPole episode with the shipped ``cartpole-dqn`` and a planner call every 10
    steps, and a short Video Pinball episode recorded as a GIF; and one (failed) job."""
    c = server.client
    specs = {
        "cartpole": {"env_id": "CartPole-v1", "model": "cartpole-dqn", "seed": 3,
                     "max_steps": 80, "planner": {"mode": "sync", "every_n": 10}},
        "pinball": {"env_id": "ALE/VideoPinball-v5", "seed": 0, "max_steps": 60,
                    "record_video": True},
    }  # fmt: skip
    ids = {}
    for name, spec in specs.items():
        r = c.post("/v1/episodes", json=spec)
        assert r.status_code == 202, r.text
        ids[name] = r.json()["id"]
    out: dict[str, Any] = {}
    for name, episode_id in ids.items():
        episode = wait_episode(c, episode_id)
        assert episode["status"] == "succeeded", episode["error"]
        out[name] = episode
    store = open_store(server.settings)
    try:
        jobs = JobRepository(store)
        job = jobs.create(kind="train", spec={"env_id": "CartPole-v1", "total_steps": 100})
        assert jobs.claim(job.id) == 1
        assert jobs.finish(job.id, "failed", error="stopped by the Firefox test")
        out["job_id"] = job.id
    finally:
        store.close()
    return out


@pytest.fixture(scope="module")
def firefox(server: LiveServer) -> Iterator[Firefox]:
    ff = Firefox()
    try:
        ff.watch_console()
        yield ff
    finally:
        ff.close()


def wait_until(ff: Firefox, expression: str, timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    guarded = f"try {{ return ({expression}); }} catch (e) {{ return null; }}"
    while True:
        try:
            value = ff.script(guarded)
        except MarionetteError:  # the page was navigating: its context went away
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not true within {timeout} s: {expression}")
        time.sleep(0.1)


def goto(ff: Firefox, server: LiveServer, path: str) -> None:
    """Open ``path``, install the collectors, wait until the page's script says it is filled."""
    ff.navigate(server.base_url + path)
    ff.script(COLLECT)
    state = wait_until(ff, "document.body && document.body.dataset.ready")
    if state != "1":
        flash = ff.script("return document.getElementById('flash').textContent")
        raise AssertionError(f"{path} failed: {flash}; errors: {page_errors(ff, server)}")


def page_errors(ff: Firefox, server: LiveServer) -> list[str]:
    """This page's errors: collected in the page, failed loads, and the console service's
    script errors and CSP reports about our origin (the browser's own chatter is left out)."""
    errors = list(ff.script("return window.__ffErrors || ['collector missing']"))
    errors += ff.script(FAILED_LOADS)
    for e in ff.console_errors():
        if e["source"].startswith(server.base_url) or "CSP" in e["category"]:
            errors.append(f"{e['category']}: {e['message']} ({e['source']})")
    return errors


def distinct_colours(png: bytes) -> int:
    image = Image.open(io.BytesIO(png)).convert("RGB")
    colours = image.getcolors(maxcolors=1 << 16)
    return len(colours) if colours is not None else 1 << 16


def check_screen(ff: Firefox, server: LiveServer, width: int) -> bytes:
    assert ff.script("return window.innerWidth") == width
    # Nothing wider than the screen (tables scroll inside their own box).
    assert ff.script("return document.documentElement.scrollWidth") <= width
    assert page_errors(ff, server) == []
    png = ff.screenshot()
    assert Image.open(io.BytesIO(png)).size[0] == width
    assert distinct_colours(png) > 8
    return png


@pytest.mark.parametrize(("width", "height"), SIZES, ids=["1280x800", "390px"])
def test_firefox_lists_render_their_data(
    server: LiveServer, episodes: dict[str, Any], firefox: Firefox, width: int, height: int
) -> None:
    ff = firefox
    ff.window_size(width, height)
    goto(ff, server, "/episodes")
    for name in ("cartpole", "pinball"):
        row = f"tr[data-id='{episodes[name]['id']}']"
        assert ff.script(f"return document.querySelector({json.dumps(row)}) !== null"), name
    assert ff.script("return document.querySelector('tbody').textContent").count("succeeded") == 2
    check_screen(ff, server, width)

    goto(ff, server, "/jobs")
    assert episodes["job_id"] in ff.script(
        "return Array.from(document.querySelectorAll('#jobs-table tbody a'))"
        ".map((a) => a.getAttribute('href')).join(' ')"
    )
    assert ff.script("return document.querySelector('tbody tr .badge').textContent") == "failed"
    check_screen(ff, server, width)

    goto(ff, server, "/models")
    names = ff.script(
        "return Array.from(document.querySelectorAll('.card')).map(c => c.dataset.name)"
    )
    assert "cartpole-dqn" in names
    check_screen(ff, server, width)


def scrub(ff: Firefox, step: int) -> dict[str, str]:
    ff.script(
        "const s = document.getElementById('scrubber'); s.value = String(arguments[0]);"
        " s.dispatchEvent(new Event('input'));",
        step,
    )
    readout: dict[str, str] = ff.script(
        "return Object.assign({}, document.getElementById('readout').dataset)"
    )
    return readout


@pytest.mark.parametrize(("width", "height"), SIZES, ids=["1280x800", "390px"])
def test_firefox_cartpole_episode_page_plots_bands_and_scrubs(
    server: LiveServer, episodes: dict[str, Any], firefox: Firefox, width: int, height: int
) -> None:
    ff, episode = firefox, episodes["cartpole"]
    timeline = server.client.get(f"/v1/episodes/{episode['id']}/strategies").json()["items"]
    ff.window_size(width, height)
    goto(ff, server, f"/episodes/{episode['id']}")
    assert ff.script("return document.querySelectorAll('rect.band').length") == len(timeline) > 1
    assert ff.script("return document.querySelectorAll('path.series').length") >= 4
    assert ff.script("return document.getElementById('scrubber').max") == "79"
    shown = set()
    for step in (55, 12):
        readout = scrub(ff, step)
        assert readout["step"] == str(step)
        out = ff.script("return document.getElementById('step-out').textContent")
        assert out == f"step {step} / 79"
        shown.add(ff.script("return document.getElementById('readout').textContent"))
        expected = [s for s in timeline if s["step"] <= step][-1]
        assert readout["strategyStep"] == str(expected["step"])
        assert readout["strategySource"] == expected["source"]
        cursors = ff.script(
            "return Array.from(document.querySelectorAll('line.cursor'))"
            ".map(l => l.getAttribute('x1'))"
        )
        assert len(cursors) >= 4
        assert len(set(cursors)) == 1  # every plot's cursor at one x
    assert len(shown) == 2  # the readout's text followed the scrubber
    check_screen(ff, server, width)


def test_firefox_narrow_episode_plots_fit_their_figures(
    server: LiveServer, episodes: dict[str, Any], firefox: Firefox
) -> None:
    """Charts drawn before the page grew a (classic, 12 px) scrollbar are redrawn to fit."""
    ff = firefox
    ff.window_size(390, 844)
    goto(ff, server, f"/episodes/{episodes['cartpole']['id']}")
    scrub(ff, 40)
    widths = ff.script(
        "return Array.from(document.querySelectorAll('figure[data-chart]'))"
        ".map(f => [f.clientWidth, Number(f.querySelector('svg').getAttribute('width'))])"
    )
    cursors = ff.script(
        "return Array.from(document.querySelectorAll('line.cursor')).map(l => l.getAttribute('x1'))"
    )
    assert all(svg <= figure for figure, svg in widths), widths
    assert len(set(cursors)) == 1, cursors


def test_firefox_videopinball_episode_page_draws_the_gif_frames(
    server: LiveServer, episodes: dict[str, Any], firefox: Firefox
) -> None:
    ff, episode = firefox, episodes["pinball"]
    gif = Image.open(io.BytesIO(server.client.get(episode["links"]["video"]).content))
    ff.window_size(1280, 800)
    goto(ff, server, f"/episodes/{episode['id']}")
    wait_until(ff, "document.getElementById('video').dataset.frames")
    assert ff.script("return document.getElementById('video').dataset.frames") == str(gif.n_frames)

    def canvas_frame() -> np.ndarray:
        url = ff.script("return document.getElementById('video').toDataURL('image/png')")
        png = base64.b64decode(url.split(",", 1)[1])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)

    for step in (0, 45, 59, 7):  # forwards, then seeking back
        readout = scrub(ff, step)
        assert readout["step"] == str(step)
        frame = int(ff.script("return document.getElementById('video').dataset.frame"))
        assert frame == step  # one frame per step plus the reset frame
        gif.seek(frame)
        expected = np.asarray(gif.convert("RGB"), dtype=np.int16)
        assert np.abs(canvas_frame() - expected).max() == 0, step
    png = check_screen(ff, server, 1280)
    if os.environ.get("CONSOLE_SCREENSHOTS") == "1":
        SHOT.parent.mkdir(parents=True, exist_ok=True)
        SHOT.write_bytes(png)
