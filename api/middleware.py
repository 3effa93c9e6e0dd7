"""Pure ASGI middleware (cheaper per request than Starlette's BaseHTTPMiddleware).

- :class:`BodyLimitMiddleware`: a request body over ``max_bytes`` gets 413 problem+json, both
  when ``Content-Length`` announces it and when a chunked body grows past it.
- :class:`MetricsMiddleware`: request latency by method, route template and status.
"""

from __future__ import annotations

import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.errors import ProblemError
from api.metrics import Metrics


def _too_large(max_bytes: int) -> ProblemError:
    return ProblemError(413, f"request body larger than {max_bytes} bytes", kind="body-too-large")


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, *, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length":
                if not value.isdigit() or int(value) > self.max_bytes:
                    await self._reject(scope, receive, send)
                    return
                break
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # Raised inside the route's body read; FastAPI re-raises HTTPExceptions
                    # unchanged, and the problem handler answers 413.
                    raise _too_large(self.max_bytes)
            return message

        await self.app(scope, limited_receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        error = _too_large(self.max_bytes)
        # The body is left unread, so the connection can't carry another request.
        error.headers = {"Connection": "close"}
        await error.as_response(scope["path"])(scope, receive, send)


class MetricsMiddleware:
    def __init__(self, app: ASGIApp, *, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_with_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_with_status)
        finally:
            route = scope.get("route")
            # The route template ("/v1/sessions/{session_id}/act"), never the raw path, so
            # the number of label values stays bounded.
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.request_latency.labels(scope["method"], template, str(status)).observe(
                time.perf_counter() - start
            )
