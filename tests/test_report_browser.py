"""The HTML report in a real browser: headless Chromium, driven over the DevTools protocol.

Chromium is started with ``--remote-debugging-pipe`` (DevTools messages as NUL-terminated JSON
on file descriptors 3 and 4), so no websocket client or port is needed. The page must load with
no console errors, hold no script, and every plot must decode and draw something (a
screenshot of each figure is not blank). Debian's ``chromium`` package provides the browser.
"""

from __future__ import annotations

import base64
import fcntl
import io
import json
import os
import select
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from analysis_fixtures import pinball_episode
from PIL import Image

from hybrid_agent.analysis.digest import digest
from hybrid_agent.analysis.plots import report_plots
from hybrid_agent.analysis.render_html import render_html
from hybrid_agent.analysis.report import build_report
from hybrid_agent.contracts import (
    STEP_ARRAYS,
    Analysis,
    EpisodeRecord,
    PlannerCall,
    Report,
    Strategy,
    StrategyChange,
)
from hybrid_agent.planner.rules import RulesPlanner

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--remote-debugging-pipe",
]
HOSTILE = (
    '<script>document.title="pwned"</script><img src=x onerror="alert(1)"> [link](javascript:x)'
)


def chromium_binary() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip(
            "chromium is not installed; install it with: apt-get install -y chromium "
            "(or: make chromium, as root)"
        )
    return path


@dataclass
class PageResult:
    errors: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    shots: list[bytes] = field(default_factory=list)  # one PNG per <img>


class Chromium:
    """A headless Chromium with one page, spoken to over the DevTools pipe."""

    def __init__(self, user_data_dir: Path) -> None:
        cmd_r, self._w = os.pipe()
        self._r, resp_w = os.pipe()
        # Move the child's ends above 10 so putting them on fds 3 and 4 can't clobber either.
        child_in = fcntl.fcntl(cmd_r, fcntl.F_DUPFD, 10)
        child_out = fcntl.fcntl(resp_w, fcntl.F_DUPFD, 10)

        def to_fds_3_and_4() -> None:
            os.dup2(child_in, 3)
            os.dup2(child_out, 4)

        self.proc = subprocess.Popen(
            [chromium_binary(), *CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}", "about:blank"],
            preexec_fn=to_fds_3_and_4,
            pass_fds=(3, 4),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for fd in (cmd_r, resp_w, child_in, child_out):
            os.close(fd)
        self._buf = b""
        self._next_id = 0
        self.events: list[dict[str, Any]] = []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)[
            "sessionId"
        ]

    def _recv(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buf:
            ready, _, _ = select.select([self._r], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                raise TimeoutError("no DevTools message from chromium in time")
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise EOFError("chromium closed the DevTools pipe")
            self._buf += chunk
        msg, _, self._buf = self._buf.partition(b"\0")
        result: dict[str, Any] = json.loads(msg)
        return result

    def call(self, method: str, timeout: float = 60.0, **params: Any) -> dict[str, Any]:
        self._next_id += 1
        msg: dict[str, Any] = {"id": self._next_id, "method": method, "params": params}
        if method.split(".")[0] != "Target":
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            reply = self._recv(deadline)
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                result: dict[str, Any] = reply.get("result", {})
                return result
            self.events.append(reply)

    def wait_for(self, event: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == event for e in self.events):
            self.events.append(self._recv(deadline))

    def load(self, path: Path) -> PageResult:
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable")
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=1100,
            height=900,
            deviceScaleFactor=1,
            mobile=False,
        )
        self.events.clear()
        self.call("Page.navigate", url=path.resolve().as_uri())
        self.wait_for("Page.loadEventFired")
        info = self.evaluate(
            "JSON.stringify({title: document.title, scripts: document.scripts.length,"
            " narrative: document.querySelector('.narrative')?.textContent ?? null,"
            " images: Array.from(document.images).map(i => {const r = i.getBoundingClientRect();"
            " return {ok: i.complete && i.naturalWidth > 0, w: i.naturalWidth,"
            " x: r.x + scrollX, y: r.y + scrollY, width: r.width, height: r.height}})})"
        )
        shots = [
            base64.b64decode(
                self.call(
                    "Page.captureScreenshot",
                    format="png",
                    captureBeyondViewport=True,
                    clip={
                        "x": im["x"],
                        "y": im["y"],
                        "width": im["width"],
                        "height": im["height"],
                        "scale": 1,
                    },
                )["data"]
            )
            for im in info["images"]
        ]
        return PageResult(errors=self.errors(), info=info, shots=shots)

    def evaluate(self, expression: str) -> Any:
        reply = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return json.loads(reply["result"]["value"])

    def errors(self) -> list[str]:
        """Console errors, uncaught exceptions and error log entries (CSP, failed loads)."""
        out = []
        for e in self.events:
            method, params = e.get("method"), e.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                out.append(json.dumps(params.get("args")))
            elif method == "Runtime.exceptionThrown":
                out.append(json.dumps(params.get("exceptionDetails")))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                out.append(params["entry"].get("text", ""))
        return out

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Any:
    chrome = Chromium(tmp_path_factory.mktemp("chromium-profile"))
    yield chrome
    chrome.close()


def episode(seed: int) -> EpisodeRecord:
    """A Video-Pinball-shaped episode with rewards, three lost lives, Q values and strategies."""
    n, rng = 1200, np.random.default_rng(seed)
    rewards = np.where(rng.random(n) < 0.05, rng.choice([100.0, 1000.0], n), 0.0)
    steps = {
        "actions": rng.integers(0, 3, n),
        "rewards": rewards,
        "shaped_rewards": rewards - 100.0 * (np.arange(n) % 400 == 399),
        "lives": 3 - np.arange(n) // 400,
        "q_max": rng.normal(500, 50, n),
        "q_mean": rng.normal(400, 50, n),
        "q_taken": rng.normal(450, 50, n),
        "obs_hash": rng.integers(1, 2**63, n, dtype=np.uint64),
    }
    strategies = [
        StrategyChange(
            step=s,
            strategy=Strategy(action_bias={"FIRE": 1.0}, horizon=100),
            source="rules",
            requested_at_step=s,
            latency_ms=0.1,
        )
        for s in range(0, n, 300)
    ]
    return EpisodeRecord(
        env_id="ALE/VideoPinball-v5",
        model=None,
        planner="rules",
        seed=seed,
        steps={k: np.asarray(v).astype(STEP_ARRAYS[k]) for k, v in steps.items()},
        action_names=["NOOP", "FIRE", "UP"],
        truncated=True,
        strategies=strategies,
    )


def hostile_report() -> Report:
    """A report with real measurements and plots whose narrative tries to inject markup."""
    records, baseline = [episode(0), episode(1)], [episode(2)]
    d = digest(records, episode_ids=["a", "b"], baseline=baseline)
    return Report(
        analysis=Analysis(findings=d.findings, narrative=HOSTILE),
        digest=d,
        planner_call=PlannerCall(capability="analyze", backend="llm", model="m"),
        plots=report_plots(records, ["a", "b"], baseline=baseline),
    )


def nonblank(png: bytes) -> bool:
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    return bool((pixels < 200).mean() > 0.01 and pixels.std() > 10)


def test_html_report_renders_in_chromium_without_errors(browser: Chromium, tmp_path: Path) -> None:
    page = tmp_path / "report.html"
    page.write_text(render_html(hostile_report()), encoding="utf-8")
    result = browser.load(page)
    assert result.errors == []
    info = result.info
    assert info["title"] == "Failure analysis: ALE/VideoPinball-v5"  # the script did not run
    assert info["scripts"] == 0 and info["narrative"] == HOSTILE  # shown as text, verbatim
    images = info["images"]
    assert len(images) == 4 and all(im["ok"] and im["w"] > 300 for im in images)
    assert len(result.shots) == 4 and all(nonblank(s) for s in result.shots)


def test_report_on_a_real_episode_renders_in_chromium(browser: Chromium, tmp_path: Path) -> None:
    episode = pinball_episode(seed=5, explore=0.1, max_steps=600)
    report = build_report([episode], planner=RulesPlanner(), episode_ids=["real"])
    page = tmp_path / "real.html"
    page.write_text(render_html(report), encoding="utf-8")
    result = browser.load(page)
    assert result.errors == []
    assert len(result.shots) == len(report.plots) == 4
    assert all(im["ok"] for im in result.info["images"]) and all(map(nonblank, result.shots))


def test_browser_harness_reports_a_blocked_external_resource(
    browser: Chromium, tmp_path: Path
) -> None:
    # The same page with one external image: the CSP refuses it and the harness must say so.
    html = render_html(hostile_report()).replace(
        "<h2>Plots</h2>", '<h2>Plots</h2><img src="http://127.0.0.1:9/x.png" alt="">'
    )
    page = tmp_path / "external.html"
    page.write_text(html, encoding="utf-8")
    result = browser.load(page)
    assert any("Content Security Policy" in e for e in result.errors), result.errors
    assert not all(im["ok"] for im in result.info["images"])


def test_blank_image_is_detected() -> None:
    white = io.BytesIO()
    Image.new("RGB", (200, 100), "white").save(white, format="PNG")
    assert not nonblank(white.getvalue())
