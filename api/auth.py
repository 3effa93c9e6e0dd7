"""API keys: when ``settings.api_keys`` is non-empty every request needs ``X-API-Key``.

The check is a pure ASGI middleware rather than a route dependency: it covers every router
(including ones added later to ``api.routers.ROUTERS``) and costs one header scan instead of a
dependency resolution per request on the act path. :func:`document_api_keys` adds the scheme to
the OpenAPI document. It denies by default: only the system routes (``/livez``, ``/readyz``,
``/metrics``), the docs (:data:`OPEN_PATHS`) and the web console's data-free page shells and
assets (``api.console.CONSOLE_PATHS``) stay open, matched on the path relative to the
app's ``root_path`` (``uvicorn --root-path``, or the app mounted under a prefix), which is the
path the router matches too.

Without keys the service is open, which is why ``hybrid-agent serve`` then refuses to bind
anything but a loopback address (:func:`check_bind`), and why the middleware then answers only
requests whose ``Host`` is a loopback name (``localhost``, ``127.0.0.0/8``, ``[::1]``, with an
optional port): a web page on some other origin can point its own DNS name at 127.0.0.1 (DNS
rebinding), but its requests still carry that name as ``Host``.
"""

from __future__ import annotations

import hmac
import ipaddress
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.types import ASGIApp, Receive, Scope, Send

from api.console import CONSOLE_PATHS
from api.errors import ProblemError, document_problems
from hybrid_agent.config import Settings

API_KEY_HEADER = "X-API-Key"
PROTECTED_PREFIX = "/v1/"
OPEN_PATHS = frozenset(
    {"/livez", "/readyz", "/metrics", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"}
)
_HEADER = API_KEY_HEADER.lower().encode()
_HOST = b"host"


def is_open_path(path: str) -> bool:
    """Whether ``path`` (relative to root_path) is served without an API key."""
    return path in OPEN_PATHS or CONSOLE_PATHS.fullmatch(path) is not None


def route_path(scope: Scope) -> str:
    """The request path relative to ``root_path``: what the router matches against.

    Servers put the root path into ``scope["path"]`` too (``/api/v1/models`` under
    ``--root-path /api``); the router strips it, and so must every check on the path.
    """
    path: str = scope["path"]
    root: str = scope.get("root_path", "")
    if root and path.startswith(root) and (len(path) == len(root) or path[len(root)] == "/"):
        return path[len(root) :] or "/"
    return path


def key_matches(given: bytes, settings: Settings) -> bool:
    # compare_digest against every key, without stopping early, so timing says nothing.
    matches = [
        hmac.compare_digest(given, key.get_secret_value().encode()) for key in settings.api_keys
    ]
    return any(matches)


class APIKeyMiddleware:
    def __init__(self, app: ASGIApp, *, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and not self.settings.api_keys:
            host = next((v for k, v in scope["headers"] if k == _HOST), None)
            if host is None or not is_loopback_host(host):
                error = ProblemError(
                    403,
                    "without API keys the service answers only requests addressed to a loopback "
                    "host (localhost, 127.0.0.1, [::1]); set HYBRID_AGENT_API_KEYS to serve "
                    "other host names",
                    kind="host-not-allowed",
                )
                await error.as_response(scope["path"])(scope, receive, send)
                return
        elif (
            scope["type"] == "http"
            and self.settings.api_keys
            and not is_open_path(route_path(scope))
        ):
            given = next((v for k, v in scope["headers"] if k == _HEADER), None)
            if given is None or not key_matches(given, self.settings):
                error = ProblemError(
                    401,
                    f"missing or unknown API key; send a configured key in {API_KEY_HEADER}",
                    kind="unauthorized",
                    headers={"WWW-Authenticate": API_KEY_HEADER},
                )
                await error.as_response(scope["path"])(scope, receive, send)
                return
        await self.app(scope, receive, send)


def document_api_keys(app: FastAPI) -> None:
    """Declare the ``X-API-Key`` scheme on every ``/v1`` operation of the OpenAPI document,
    and the problems every operation can answer with (:func:`api.errors.document_problems`)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title,
                version=app.version,
                description=app.description,
                routes=app.routes,
            )
            schema.setdefault("components", {})["securitySchemes"] = {
                "APIKey": {"type": "apiKey", "in": "header", "name": API_KEY_HEADER}
            }
            for path, operations in schema["paths"].items():
                if path.startswith(PROTECTED_PREFIX):
                    for operation in operations.values():
                        operation["security"] = [{"APIKey": []}]
            document_problems(schema, protected=lambda path: path not in OPEN_PATHS)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def is_loopback_host(header: bytes) -> bool:
    """Whether a ``Host`` header names a loopback host: ``localhost``, 127.0.0.0/8 or ``[::1]``,
    each with an optional port."""
    try:
        host = header.decode("ascii").strip().lower()
    except UnicodeDecodeError:
        return False
    if host.startswith("["):  # [v6] or [v6]:port
        inner, sep, rest = host[1:].partition("]")
        if not sep or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            return False
        return _is_loopback_ip(inner)
    name, _, port = host.partition(":")
    if port and not port.isdigit():
        return False
    return name == "localhost" or _is_loopback_ip(name)


def _is_loopback_ip(text: str) -> bool:
    try:
        return ipaddress.ip_address(text).is_loopback
    except ValueError:
        return False


def check_bind(host: str, settings: Settings) -> None:
    """Refuse a non-loopback bind address when no API keys are configured."""
    if not settings.api_keys and not is_loopback(host):
        raise ValueError(
            f"refusing to listen on {host!r} without API keys: anyone who can reach it could "
            f"run episodes and jobs. Set HYBRID_AGENT_API_KEYS (a JSON list, e.g. "
            f"'[\"a-long-random-key\"]') or bind 127.0.0.1."
        )
