"""A real uvicorn server on 127.0.0.1 (a free port) for API tests, with a tmp data directory.

Use the fixtures (import them into a test module: ``from server_fixture import live_server``)::

    def test_x(live_server: LiveServer) -> None:
        r = live_server.client.get("/v1/models")

or the context manager, e.g. to restart on the same data directory or to pass settings::

    settings = server_settings_for(tmp_path, api_keys=["a-key-of-16-chars-or-more"])
    with run_server(settings) as server:
        ...
    with run_server(settings) as server:  # same database and artifacts: a restart
        ...

The server runs in a thread of the test process (its lifespan runs fully: migrations, model
registration, lifespan hooks) and is stopped, waiting for the lifespan's shutdown, on exit.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import db_backends
import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from api.app import create_app
from hybrid_agent.config import Settings, get_settings

T = TypeVar("T")
START_TIMEOUT_S = 60.0


@dataclass
class LiveServer:
    settings: Settings
    app: FastAPI
    base_url: str
    client: httpx.Client  # base_url set; default timeout 30 s


def server_settings_for(tmp_path: Path, **overrides: Any) -> Settings:
    """Settings for a test server: data under ``tmp_path/data``, one torch thread, and the
    database of the module's backend for that directory (``db_backends.current()``: the SQLite
    file there, or a PostgreSQL database of its own — the same one when asked again)."""
    overrides.setdefault("torch_threads", 1)
    overrides.setdefault("database_url", db_backends.current().url_for(tmp_path / "data"))
    return get_settings(data_dir=tmp_path / "data", **overrides)


@contextmanager
def run_server(
    settings: Settings,
    *,
    app_factory: Callable[[Settings], FastAPI] = create_app,
    root_path: str = "",
) -> Iterator[LiveServer]:
    """Start ``app_factory(settings)`` under uvicorn on 127.0.0.1:<free port>; stop it on exit.

    ``root_path`` is uvicorn's ``--root-path``: the app is told it lives under that prefix, as
    behind a proxy that strips it, so requests still go to ``/v1/...``.
    """
    app = app_factory(settings)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            log_level="warning",
            lifespan="on",
            timeout_graceful_shutdown=30,
            root_path=root_path,
        )
    )
    thread = threading.Thread(
        target=server.run, kwargs={"sockets": [sock]}, name=f"uvicorn-{port}", daemon=True
    )
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started:
        if not thread.is_alive():
            sock.close()
            raise RuntimeError("uvicorn exited during startup (see the log above)")
        if time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"uvicorn did not start within {START_TIMEOUT_S} s")
        time.sleep(0.01)
    base_url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base_url, timeout=30.0) as client:
            yield LiveServer(settings=settings, app=app, base_url=base_url, client=client)
    finally:
        server.should_exit = True
        thread.join(timeout=60)
        sock.close()
        if thread.is_alive():
            raise RuntimeError("uvicorn did not shut down within 60 s")


def poll(fetch: Callable[[], T], until: Callable[[T], bool], *, timeout_s: float = 120.0) -> T:
    """Call ``fetch`` until ``until(result)`` holds; return that result (or fail on timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = fetch()
        if until(result):
            return result
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s} s; last: {result!r}")
        time.sleep(0.05)


def wait_episode(client: httpx.Client, episode_id: str, *, timeout_s: float = 120.0) -> Any:
    """The episode's JSON once it has finished (succeeded or failed)."""

    def fetch() -> Any:
        r = client.get(f"/v1/episodes/{episode_id}")
        r.raise_for_status()
        return r.json()

    return poll(fetch, lambda e: e["status"] in ("succeeded", "failed"), timeout_s=timeout_s)


def write_random_checkpoint(path: Path, env_id: str = "CartPole-v1", *, seed: int = 0) -> Path:
    """A checkpoint directory with an untrained network for ``env_id`` (for registry tests).

    Put it under ``settings.models_dir / NAME`` before the server starts to register it as NAME.
    """
    import torch

    from hybrid_agent.envs import action_names, env_family, make_env
    from hybrid_agent.executor import build_q_network, get_preset
    from hybrid_agent.executor.checkpoint import make_meta, write_checkpoint
    from hybrid_agent.executor.config import preset_for

    env = make_env(env_id)
    shape, dtype, names = (
        env.observation_space.shape,
        env.observation_space.dtype,
        action_names(env),
    )
    env.close()
    assert shape is not None and dtype is not None
    config = get_preset(preset_for(env_family(env_id)))
    torch.manual_seed(seed)
    network = build_q_network(config, shape, len(names), speed=False)
    meta = make_meta(
        env_id=env_id,
        config=config.replace(bf16=False, channels_last=False),
        network=network,
        obs_dtype=str(dtype),
        action_names=names,
        steps_trained=0,
        metrics={"eval_mean_return": 0.0},
    )
    return write_checkpoint(path, meta, network, extra=lambda _: None)


@pytest.fixture
def server_settings(tmp_path: Path) -> Settings:
    return server_settings_for(tmp_path)


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    """A server with default test settings (``server_settings_for(tmp_path)``)."""
    with run_server(server_settings_for(tmp_path)) as server:
        yield server
