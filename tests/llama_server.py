"""A real OpenAI-compatible LLM server for tests: llama-cpp-python's, on a tiny GGUF model.

    reason = llama_server_available()
    if reason is not None:
        pytest.skip(reason)
    model = write_tiny_gguf(tmp_path / "tiny.gguf")  # tests/tiny_gguf.py
    with run_llama_server(model, log_dir=tmp_path) as server:
        httpx.post(f"{server.base_url}/chat/completions", json={"model": server.model, ...})

The server is a separate process (``python -m llama_cpp.server``, one uvicorn worker) bound to
127.0.0.1 on a free port; its output goes to a log file, whose tail is in the error when it
does not come up. ``server.kill()`` SIGKILLs it (a server dying mid-episode).
"""

from __future__ import annotations

import functools
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

INSTALL = "pip install 'llama-cpp-python[server]==0.3.36' gguf"
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0
LOG_TAIL_CHARS = 4000


@functools.cache
def llama_server_available() -> str | None:
    """None when llama-cpp-python's server imports here, else a skip reason saying how to get it."""
    try:
        # The app module, not just the package: it imports the [server] extra's dependencies
        # (fastapi, sse-starlette, starlette-context, pydantic-settings).
        import gguf  # noqa: F401
        import llama_cpp
        import llama_cpp.server.app  # noqa: F401
    except Exception as exc:  # ImportError, or OSError when libllama fails to load
        return (
            f"llama-cpp-python's server is not importable ({type(exc).__name__}: {exc}); "
            f"install it with `{INSTALL}` (or `make test`, which installs it)"
        )
    return None


@dataclass
class LlamaServer:
    base_url: str  # ".../v1", what an OpenAI client takes
    model: str  # the alias to send as "model"
    process: subprocess.Popen[bytes]
    log_path: Path

    def kill(self) -> None:
        """SIGKILL the server (no clean shutdown) and reap it."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
        self.process.wait()

    def completions_served(self) -> int:
        """Chat completions the server has answered, whatever the status (its access log)."""
        if not self.log_path.exists():
            return 0
        return self.log_path.read_text(errors="replace").count('"POST /v1/chat/completions ')

    def log_tail(self, chars: int = LOG_TAIL_CHARS) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return text[-chars:]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _server_env() -> dict[str, str]:
    """This environment minus what the server would read as settings.

    Its settings are pydantic BaseSettings, so e.g. API_KEY or N_CTX in the environment would
    silently change it; and HOST, PORT and CONFIG_FILE override the command line.
    """
    from llama_cpp.server.settings import Settings

    drop = {name.upper() for name in Settings.model_fields} | {"HOST", "PORT", "CONFIG_FILE"}
    return {k: v for k, v in os.environ.items() if k.upper() not in drop}


@contextmanager
def run_llama_server(
    model_path: Path,
    *,
    n_ctx: int = 2048,
    model_alias: str = "tiny",
    n_threads: int = 1,
    log_dir: Path | None = None,
    start_timeout_s: float = START_TIMEOUT_S,
) -> Iterator[LlamaServer]:
    """Start the server on ``model_path``; yield it once ``GET /v1/models`` answers; stop it.

    ``n_threads`` is for both generation and prompt processing: the test machine is small.
    """
    log_dir = Path(tempfile.mkdtemp(prefix="llama-server-")) if log_dir is None else log_dir
    log_path = log_dir / f"llama-server-{model_alias}.log"
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "llama_cpp.server",
        "--model",
        str(model_path),
        "--model_alias",
        model_alias,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--n_ctx",
        str(n_ctx),
        "--n_threads",
        str(n_threads),
        "--n_threads_batch",
        str(n_threads),
    ]
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=_server_env()
        )
    server = LlamaServer(f"http://127.0.0.1:{port}/v1", model_alias, process, log_path)
    try:
        _wait_until_up(server, start_timeout_s)
        yield server
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                server.kill()


def _wait_until_up(server: LlamaServer, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    last: str = "no answer yet"
    while True:
        if server.process.poll() is not None:
            raise RuntimeError(
                f"llama server exited with {server.process.returncode} before answering; "
                f"log {server.log_path}:\n{server.log_tail()}"
            )
        try:
            r = httpx.get(f"{server.base_url}/models", timeout=5.0)
            if r.status_code == 200:
                return
            last = f"HTTP {r.status_code}: {r.text[:200]}"
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}: {exc}"
        if time.monotonic() > deadline:
            raise RuntimeError(
                f"llama server not up within {timeout_s} s (last: {last}); "
                f"log {server.log_path}:\n{server.log_tail()}"
            )
        time.sleep(0.1)
