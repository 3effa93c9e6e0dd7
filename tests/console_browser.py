"""Drive the web console in headless Chromium like a person would (clicks, typing, scrolling).

Built on the DevTools-pipe harness of ``test_report_browser`` (no websocket client needed), with
several tabs, navigation by URL, waits on page state, real mouse clicks at an element's centre,
network drops (:class:`DropProxy`) and screenshots. :func:`require_chromium`
skips a test, naming the install command, when Debian's ``chromium`` is missing.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image
from test_report_browser import Chromium

INSTALL = "apt-get update && apt-get install -y chromium  (or: make chromium)"
WAIT_S = 120.0  # generous: waits end as soon as the condition holds
LINGER_RESET = b"\x01\x00\x00\x00\x00\x00\x00\x00"  # struct linger {on, 0 s}: close = reset


def require_chromium() -> None:
    if shutil.which("chromium") is None and shutil.which("chromium-browser") is None:
        pytest.skip(f"chromium is not installed; install it with: {INSTALL}")


def nonblank(png: bytes) -> bool:
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    return bool(pixels.std() > 8)


class ConsoleBrowser(Chromium):
    def __init__(self, profile: Path, base_url: str) -> None:
        super().__init__(profile)
        self.base_url = base_url
        self.tabs = {"main": self.session}
        self._prepare()
        self.marks: dict[str, int] = {"main": 0}

    def _prepare(self) -> None:
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")
        self.viewport(1280, 800)

    def viewport(self, width: int, height: int, *, mobile: bool = False) -> None:
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=mobile,
        )

    def new_tab(self, name: str) -> None:
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        sid = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        self.tabs[name] = sid
        with self.tab(name):
            self._prepare()
        self.marks[name] = len(self.events)

    @contextmanager
    def tab(self, name: str) -> Iterator[None]:
        old, self.session = self.session, self.tabs[name]
        try:
            yield
        finally:
            self.session = old

    def _name(self) -> str:
        return next(k for k, v in self.tabs.items() if v == self.session)

    def pump(self, seconds: float = 0.05) -> None:
        """Read whatever DevTools sent meanwhile (events), for up to ``seconds``."""
        deadline = time.monotonic() + seconds
        try:
            while True:
                self.events.append(self._recv(deadline))
        except TimeoutError:
            pass

    def goto(self, path: str, *, ready: bool = True) -> None:
        """Open ``path`` and, with ``ready``, wait until the page's script says it is filled."""
        self.marks[self._name()] = start = len(self.events)
        self.call("Page.navigate", url=self.base_url + path)
        deadline = time.monotonic() + WAIT_S
        while not any(
            e.get("method") == "Page.loadEventFired" and e.get("sessionId") == self.session
            for e in self.events[start:]
        ):
            self.events.append(self._recv(deadline))
        if ready:
            self.wait_ready()

    def wait_ready(self) -> None:
        state = self.wait_until("document.body && document.body.dataset.ready")
        if state != "1":
            flash = self.evaluate_raw("document.getElementById('flash').textContent")
            raise AssertionError(f"the page failed: {flash}; errors: {self.tab_errors()}")

    def evaluate_raw(self, expression: str, *, await_promise: bool = False) -> Any:
        reply = self.call(
            "Runtime.evaluate",
            expression=expression,
            returnByValue=True,
            awaitPromise=await_promise,
        )
        if "exceptionDetails" in reply:
            raise RuntimeError(json.dumps(reply["exceptionDetails"]))
        return reply["result"].get("value")

    def wait_until(self, expression: str, timeout: float = WAIT_S) -> Any:
        deadline = time.monotonic() + timeout
        guarded = f"(() => {{ try {{ return ({expression}); }} catch (e) {{ return null; }} }})()"
        while True:
            try:
                value = self.evaluate_raw(guarded)
            except RuntimeError:  # the page was navigating: its context went away
                value = None
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"not true within {timeout} s: {expression}")
            self.pump(0.1)

    def center(self, selector: str) -> tuple[float, float]:
        box = self.evaluate_raw(
            f"(() => {{ const e = document.querySelector({json.dumps(selector)});"
            " e.scrollIntoView({block: 'center', inline: 'nearest'});"
            " const r = e.getBoundingClientRect();"
            " return [r.left, r.top, r.width, r.height]; })()"
        )
        assert box is not None, selector
        return box[0] + box[2] / 2, box[1] + box[3] / 2

    def click_at(self, x: float, y: float) -> None:
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def click(self, selector: str, *, fraction: float | None = None) -> None:
        """A real mouse click on the element's centre (or at ``fraction`` of its width)."""
        x, y = self.center(selector)
        if fraction is not None:
            left, _, width, _ = self.evaluate_raw(
                f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
                ".getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; })()"
            )
            x = left + width * fraction
        self.click_at(x, y)

    def type_into(self, selector: str, text: str) -> None:
        """Focus a field, clear it and type ``text`` as keystrokes."""
        self.evaluate_raw(
            f"(() => {{ const e = document.querySelector({json.dumps(selector)});"
            " e.focus(); e.select && e.select(); })()"
        )
        self.call("Input.dispatchKeyEvent", type="keyDown", key="Backspace", code="Backspace")
        self.call("Input.dispatchKeyEvent", type="keyUp", key="Backspace", code="Backspace")
        self.call("Input.insertText", text=text)

    def screenshot(
        self, path: Path | None = None, *, clip_selector: str | None = None, full: bool = False
    ) -> bytes:
        self.call("Page.bringToFront")  # a tab in the background draws no frames
        params: dict[str, Any] = {"format": "png"}
        if clip_selector is not None:
            x, y, w, h = self.evaluate_raw(
                f"(() => {{ const e = document.querySelector({json.dumps(clip_selector)});"
                " e.scrollIntoView({block: 'center'}); const r = e.getBoundingClientRect();"
                " return [r.left + scrollX, r.top + scrollY, r.width, r.height]; })()"
            )
            params.update(clip={"x": x, "y": y, "width": w, "height": h, "scale": 1})
            params["captureBeyondViewport"] = True
        elif full:
            w, h = self.evaluate_raw(
                "[document.documentElement.scrollWidth, document.documentElement.scrollHeight]"
            )
            params.update(clip={"x": 0, "y": 0, "width": w, "height": min(h, 4000), "scale": 1})
            params["captureBeyondViewport"] = True
        else:
            self.evaluate_raw("window.scrollTo(0, 0)")
        png = base64.b64decode(self.call("Page.captureScreenshot", **params)["data"])
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(png)
        return png

    def tab_errors(self) -> list[str]:
        """Console errors, exceptions, CSP violations and failed loads of this tab's page."""
        mine = [
            e for e in self.events[self.marks[self._name()] :] if e.get("sessionId") == self.session
        ]
        saved, self.events = self.events, mine
        try:
            return self.errors()
        finally:
            self.events = saved


class DropProxy:
    """A TCP proxy on 127.0.0.1 in front of the server; :meth:`drop` cuts every open connection
    (what a network drop does to a streaming response), later connections go through again."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.base_url = f"http://127.0.0.1:{self.port}"
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []
        self._closed = False
        threading.Thread(target=self._accept, name="drop-proxy", daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            with self._lock:
                self._open += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while chunk := src.recv(65536):
                dst.sendall(chunk)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def drop(self) -> int:
        """Reset every connection open now; returns how many there were."""
        with self._lock:
            sockets, self._open = self._open, []
        for s in sockets:
            # shutdown first: it wakes the pump threads blocked in recv (a bare close would not
            # release the socket while they hold it), then close with a reset.
            with suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_RESET)
            with suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with suppress(OSError):
                s.close()
        return len(sockets) // 2

    def close(self) -> None:
        self._closed = True
        self.listener.close()
        self.drop()
