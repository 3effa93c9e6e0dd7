"""A scripted OpenAI-compatible chat-completions server for tests (real HTTP on loopback).

Usage::

    from openai_stub import OpenAIStub, Reply, chat_reply

    with OpenAIStub() as stub:                      # uvicorn in a thread, 127.0.0.1, free port
        stub.script(Reply(status=500), chat_reply({"horizon": 10}))
        ...  # point a client at stub.base_url ("http://127.0.0.1:PORT/v1")
        assert len(stub.requests) == 2              # what the server received, in order

or as a pytest fixture, importing it into a test module (pytest finds it by its name)::

    from openai_stub import openai_stub_fixture  # noqa: F401  (registers `openai_stub`)

    def test_x(openai_stub: OpenAIStub) -> None: ...

Each POST to ``.../chat/completions`` takes the next scripted reply; when the script is empty,
``stub.default`` answers (when set), else a 500 saying the script is exhausted. A reply may also
be a function of the request body, for servers that must answer whatever is asked. A reply
with ``hold=event`` stays open until the test sets the event (calls kept in flight).
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import uvicorn
from pydantic import BaseModel
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response, StreamingResponse
from starlette.routing import Route


@dataclass(frozen=True)
class Reply:
    """One scripted HTTP answer."""

    status: int = 200
    body: dict[str, Any] | str | None = None  # dict -> JSON; str -> sent as is
    delay_s: float = 0.0  # wait before answering (for deadline tests)
    headers: dict[str, str] = field(default_factory=dict)
    chunked: bool = False  # send a str body in 64 KiB chunks, without Content-Length
    # Hold the reply until this event is set (for tests that need calls in flight; the server
    # keeps answering other requests meanwhile). Held at most HOLD_LIMIT_S.
    hold: threading.Event | None = None


ReplyFn = Callable[[dict[str, Any]], Reply]
HOLD_LIMIT_S = 120.0  # a held reply is sent after this even if the test never releases it


def chat_reply(
    content: str | dict[str, Any] | BaseModel | None,
    *,
    finish_reason: str = "stop",
    refusal: str | None = None,
    prompt_tokens: int = 50,
    completion_tokens: int = 20,
    model: str = "stub-model",
    delay_s: float = 0.0,
) -> Reply:
    """A 200 chat.completion whose message content is ``content`` (dicts/models as JSON)."""
    if isinstance(content, BaseModel):
        content = content.model_dump_json()
    elif isinstance(content, dict):
        content = json.dumps(content)
    message: dict[str, Any] = {"role": "assistant", "content": content}
    if refusal is not None:
        message["refusal"] = refusal
    body = {
        "id": "chatcmpl-stub",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "message": message, "finish_reason": finish_reason}],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "total_tokens": prompt_tokens + completion_tokens,
        },
    }
    return Reply(body=body, delay_s=delay_s)


def error_reply(status: int, message: str = "error", **headers: str) -> Reply:
    """An OpenAI-style error body with ``status``; headers as keywords (``Retry_After="1"``)."""
    body = {"error": {"message": message, "type": "stub_error", "code": status}}
    return Reply(status, body, headers={k.replace("_", "-"): v for k, v in headers.items()})


@dataclass(frozen=True)
class RecordedRequest:
    path: str
    headers: dict[str, str]
    body: Any  # parsed JSON, or the raw text when it wasn't JSON
    received_at: float  # time.monotonic() when the request arrived

    @property
    def response_format(self) -> dict[str, Any] | None:
        return self.body.get("response_format") if isinstance(self.body, dict) else None

    @property
    def messages(self) -> list[dict[str, Any]]:
        return self.body.get("messages", []) if isinstance(self.body, dict) else []


class OpenAIStub:
    """The scripted server. Thread-safe: the test thread scripts, the server thread answers."""

    def __init__(self) -> None:
        self.requests: list[RecordedRequest] = []
        self.default: Reply | ReplyFn | None = None
        self._script: deque[Reply | ReplyFn] = deque()
        self._lock = threading.Lock()
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self.port = 0
        self.models = ["stub-model"]  # what GET .../models lists
        self.props: dict[str, Any] | None = None  # GET /props (llama-server), when set

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def script(self, *replies: Reply | ReplyFn) -> None:
        """Append replies, answered in order."""
        with self._lock:
            self._script.extend(replies)

    def reset(self) -> None:
        with self._lock:
            self._script.clear()
            self.requests.clear()
            self.default = None

    @property
    def pending(self) -> int:
        """Scripted replies not yet used."""
        with self._lock:
            return len(self._script)

    # -------------------------------------------------------------- serving

    async def _chat(self, request: Request) -> Response:
        raw = await request.body()
        try:
            body: Any = json.loads(raw)
        except ValueError:
            body = raw.decode(errors="replace")
        with self._lock:
            self.requests.append(
                RecordedRequest(request.url.path, dict(request.headers), body, time.monotonic())
            )
            reply = self._script.popleft() if self._script else self.default
        if reply is None:
            reply = error_reply(500, "stub script exhausted")
        elif callable(reply):
            reply = reply(body if isinstance(body, dict) else {})
        if reply.delay_s:
            await asyncio.sleep(reply.delay_s)
        if reply.hold is not None:
            await asyncio.to_thread(reply.hold.wait, HOLD_LIMIT_S)
        if isinstance(reply.body, str) and reply.chunked:
            data = reply.body.encode()
            chunks = (data[i : i + 65536] for i in range(0, len(data), 65536))
            return StreamingResponse(chunks, reply.status, reply.headers, "application/json")
        if isinstance(reply.body, str):
            return Response(reply.body, reply.status, reply.headers, media_type="application/json")
        return JSONResponse(reply.body, reply.status, reply.headers)

    async def _models(self, request: Request) -> Response:
        return JSONResponse({"object": "list", "data": [{"id": m} for m in self.models]})

    async def _props(self, request: Request) -> Response:
        if self.props is None:
            return JSONResponse({"error": "not found"}, 404)
        return JSONResponse(self.props)

    def start(self) -> OpenAIStub:
        routes = [
            Route("/{prefix:path}/chat/completions", self._chat, methods=["POST"]),
            Route("/{prefix:path}/models", self._models, methods=["GET"]),
            Route("/props", self._props, methods=["GET"]),
        ]
        app = Starlette(routes=routes)
        # Bind the socket ourselves so the port is known before the server thread runs.
        # proto=IPPROTO_TCP, as asyncio needs it to set TCP_NODELAY on accepted connections
        # (without it, Nagle + delayed ACK add ~40 ms to every reply).
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        # A short graceful shutdown: a test may leave a deliberately slow reply in flight.
        config = uvicorn.Config(
            app, log_level="warning", lifespan="off", timeout_graceful_shutdown=1
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("OpenAI stub server did not start")
            time.sleep(0.005)
        return self

    def stop(self) -> None:
        if self._server is not None and self._thread is not None:
            self._server.should_exit = True
            self._thread.join(timeout=10)
        self._server = self._thread = None

    def __enter__(self) -> OpenAIStub:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


@pytest.fixture(name="openai_stub")
def openai_stub_fixture() -> Iterator[OpenAIStub]:
    """A fresh, running stub per test."""
    with OpenAIStub() as stub:
        yield stub


# ------------------------------------------------------------------ servers of one dialect

# Minimal valid answers per answer kind, told apart by the task line of the system prompt.
_ANSWERS = {
    "Task: choose a strategy": {"horizon": 50, "rationale": "hold"},
    "Task: design reward shaping": {"terms": []},
    "Task: design a training curriculum": {"stages": [{"name": "all", "budget_steps": 1000}]},
    "Task: explain the failures": {"narrative": "nothing stood out"},
}
# How servers of each dialect answer a request in another one (status, message)
_REJECTIONS = {
    "json_schema": (400, "response_format: json_object is not supported, use json_schema"),
    "json_object_schema": (
        500,
        "1 validation error for CreateChatCompletionRequest\nresponse_format.type\n"
        "  Input should be 'text' or 'json_object'",
    ),
    "json_object": (400, "Unsupported response_format: json_schema"),
    "prompt": (422, "response_format is not supported by this server"),
}


def _dialect_of(body: dict[str, Any]) -> str:
    fmt = body.get("response_format")
    if fmt is None:
        return "prompt"
    if fmt.get("type") == "json_schema":
        return "json_schema"
    return "json_object_schema" if "schema" in fmt else "json_object"


def dialect_server(dialect: str) -> ReplyFn:
    """A server that speaks only ``dialect`` (rejecting the others the way such servers do)
    and answers every answer kind with a minimal valid answer."""
    accepts = {
        # llama-cpp-python takes plain json_object too; OpenAI-style servers take json_object
        "json_object_schema": {"json_object_schema", "json_object", "prompt"},
        "json_object": {"json_object", "prompt"},
        "json_schema": {"json_schema", "json_object", "prompt"},
        "prompt": {"prompt"},
    }[dialect]

    def reply(body: dict[str, Any]) -> Reply:
        if _dialect_of(body) not in accepts:
            status, message = _REJECTIONS[dialect]
            return error_reply(status, message)
        system = body.get("messages", [{}])[0].get("content", "")
        answer = next((a for task, a in _ANSWERS.items() if task in system), {})
        return chat_reply(answer, prompt_tokens=len(system) // 4, completion_tokens=12)

    return reply
