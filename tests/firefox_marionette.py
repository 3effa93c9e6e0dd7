"""Headless Firefox driven over Marionette, its native remote protocol (no geckodriver).

Marionette is length-prefixed JSON over TCP: each message is ``<len>:<json>``. On connect the
browser sends ``{"applicationType": "gecko", "marionetteProtocol": 3}``; a command is
``[0, id, name, params]`` and its reply ``[1, id, error_or_null, result]``. Command names are
WebDriver's with a ``WebDriver:`` prefix (``WebDriver:Navigate``, ``WebDriver:ExecuteScript``...).

:class:`Firefox` starts ``firefox-esr`` (or ``firefox``) headless with a fresh profile whose
``user.js`` puts Marionette on a free port; :meth:`Firefox.close` kills it and removes the profile.
With ``-remote-allow-system-access`` it may run script in the browser's own (chrome) context:
:meth:`Firefox.watch_console` listens there to the console service, which receives every page's
script errors and CSP reports, also those raised before a page's own listeners could exist.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

START_TIMEOUT_S = 120.0  # generous: the machine may be busy; waits end as soon as it is up
PREFS = {
    "marionette.port": 0,  # replaced by a free port
    "browser.shell.checkDefaultBrowser": False,
    "browser.startup.homepage_override.mstone": "ignore",
    "datareporting.policy.dataSubmissionEnabled": False,
    "toolkit.telemetry.reportingpolicy.firstRun": False,
    "app.update.disabledForTesting": True,
    "app.normandy.enabled": False,
    "messaging-system.rsexperimentloader.enabled": False,
    "network.captive-portal-service.enabled": False,
    "network.connectivity-service.enabled": False,
}
WATCH = """
const w = Services.wm.getMostRecentWindow(null);
if (!w.__consoleErrors) {
  w.__consoleErrors = [];
  Services.console.registerListener({ observe(m) {
    if (!(m instanceof Ci.nsIScriptError) || m.flags & Ci.nsIScriptError.warningFlag) return;
    if (m.flags & Ci.nsIScriptError.infoFlag) return;
    w.__consoleErrors.push({category: m.category, message: m.errorMessage, source: m.sourceName});
  } });
}
return true;
"""


def find_firefox() -> str | None:
    return shutil.which("firefox-esr") or shutil.which("firefox")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class MarionetteError(RuntimeError):
    pass


class Firefox:
    def __init__(self, *, binary: str | None = None, timeout_s: float = START_TIMEOUT_S) -> None:
        binary = binary or find_firefox()
        if binary is None:
            raise FileNotFoundError("firefox-esr / firefox is not on PATH")
        self.profile = Path(tempfile.mkdtemp(prefix="ff-marionette-"))
        self.port = free_port()
        prefs = {**PREFS, "marionette.port": self.port}
        lines = [f"user_pref({json.dumps(k)}, {json.dumps(v)});" for k, v in prefs.items()]
        (self.profile / "user.js").write_text("\n".join(lines) + "\n")
        self.log = (self.profile / "firefox.log").open("wb")
        self.proc: subprocess.Popen[bytes] | None = subprocess.Popen(
            [
                binary,
                "--headless",
                "--marionette",
                "-remote-allow-system-access",
                "-no-remote",
                "-profile",
                str(self.profile),
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its content processes share its group: close kills all
        )
        self._id = 0
        self.sock: socket.socket | None = None
        try:
            self._connect(timeout_s)
            self.command("WebDriver:NewSession", {"capabilities": {}})
        except BaseException:
            self.close()
            raise

    def _connect(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise RuntimeError(f"firefox exited ({self.proc.returncode}): {self.log_text()}")
            try:
                self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"marionette not listening within {timeout_s} s") from None
                time.sleep(0.2)
        self.sock.settimeout(timeout_s)
        self._buf = b""
        hello = self._recv()
        if hello.get("applicationType") != "gecko":
            raise MarionetteError(f"unexpected greeting: {hello}")

    def _recv(self) -> Any:
        assert self.sock is not None
        while b":" not in self._buf:
            self._buf += self._read()
        size, self._buf = self._buf.split(b":", 1)
        while len(self._buf) < int(size):
            self._buf += self._read()
        body, self._buf = self._buf[: int(size)], self._buf[int(size) :]
        return json.loads(body)

    def _read(self) -> bytes:
        assert self.sock is not None
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("marionette closed the connection")
        return chunk

    def command(self, name: str, params: dict[str, Any] | None = None) -> Any:
        assert self.sock is not None
        self._id += 1
        data = json.dumps([0, self._id, name, params or {}]).encode()
        self.sock.sendall(str(len(data)).encode() + b":" + data)
        while True:
            kind, msg_id, error, result = self._recv()
            if kind == 1 and msg_id == self._id:
                break
        if error is not None:
            raise MarionetteError(f"{name}: {error.get('error')}: {error.get('message')}")
        return result.get("value") if isinstance(result, dict) else result

    # ------------------------------------------------------------------ conveniences
    def navigate(self, url: str) -> None:
        self.command("WebDriver:Navigate", {"url": url})

    def script(self, body: str, *args: Any) -> Any:
        """Run ``body`` (a function body: ``return ...``) in the page; ``arguments`` = args."""
        return self.command("WebDriver:ExecuteScript", {"script": body, "args": list(args)})

    def window_size(self, width: int, height: int) -> None:
        """Resize the window. The browser window's own CSS sets a minimum width (500 px);
        lifted here so that a phone-sized width (390 px) is a real 390 px viewport."""
        self.chrome("document.documentElement.style.minWidth = '0px'; return true;")
        self.command("WebDriver:SetWindowRect", {"width": width, "height": height})

    def screenshot(self, *, full: bool = False) -> bytes:
        return base64.b64decode(self.command("WebDriver:TakeScreenshot", {"full": full}))

    def chrome(self, body: str) -> Any:
        """Run ``body`` in the browser's privileged (chrome) context."""
        self.command("Marionette:SetContext", {"value": "chrome"})
        try:
            return self.script(body)
        finally:
            self.command("Marionette:SetContext", {"value": "content"})

    def watch_console(self) -> None:
        self.chrome(WATCH)

    def console_errors(self, clear: bool = True) -> list[dict[str, str]]:
        """Script errors and CSP reports the console service received since the last call."""
        js = "const w = Services.wm.getMostRecentWindow(null); const e = w.__consoleErrors;"
        errors: list[dict[str, str]] = self.chrome(
            js + (" w.__consoleErrors = [];" if clear else "") + " return e;"
        )
        return errors

    def log_text(self) -> str:
        self.log.flush()
        return (self.profile / "firefox.log").read_text(errors="replace")[-4000:]

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.settimeout(10)
                self.command("WebDriver:DeleteSession")
            except (OSError, MarionetteError, ValueError):
                pass
            self.sock.close()
            self.sock = None
        if self.proc is not None:
            with suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            self.proc = None
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)
