"""How an OpenAI-compatible server takes structured output, and what its error replies mean.

Servers agree on ``/chat/completions`` but not on how to ask for JSON that follows a schema:

========================  ==============================================================
dialect                   ``response_format`` sent
========================  ==============================================================
``json_schema``           ``{"type": "json_schema", "json_schema": {"name", "strict",
                          "schema"}}`` — OpenAI, vLLM, llama.cpp's ``llama-server``,
                          Ollama from 0.5
``json_object_schema``    ``{"type": "json_object", "schema": S}`` — llama-cpp-python's
                          server (it decodes under a grammar built from ``S``)
``json_object``           ``{"type": "json_object"}``, the schema in the system prompt
``prompt``                none; the schema in the system prompt only
========================  ==============================================================

The planner tries them in that order (the strongest guarantee first), moves on only when an
error reply *means* "this form is not supported" (:func:`read_error`), and remembers per
endpoint what worked (:class:`EndpointMemory`). ``planner.dialect`` pins one.

A context-length error is not a dialect rejection: it says the prompt is too long, and often
how long the context is (``n_ctx``), which the planner uses to trim the prompt.
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from typing import Any, Literal, get_args

from hybrid_agent.contracts import Dialect

DIALECTS: tuple[Dialect, ...] = get_args(Dialect)  # the order they are tried in


def response_format(dialect: Dialect, name: str, schema: dict[str, Any]) -> dict[str, Any] | None:
    """The ``response_format`` field of a request in ``dialect`` (None: leave it out)."""
    if dialect == "json_schema":
        return {
            "type": "json_schema",
            "json_schema": {"name": name, "strict": True, "schema": schema},
        }
    if dialect == "json_object_schema":
        return {"type": "json_object", "schema": schema}
    if dialect == "json_object":
        return {"type": "json_object"}
    return None


def schema_in_prompt(dialect: Dialect) -> bool:
    """Whether the schema must be spelled out in the prompt (the server does not enforce it)."""
    return dialect in ("json_object", "prompt")


# ---------------------------------------------------------------------- reading error replies

ErrorKind = Literal["context", "dialect", "other"]

# Errors about the prompt's length, as the servers word them:
#  OpenAI / vLLM / llama-cpp-python: "This model's maximum context length is 2048 tokens.
#    However, you requested 7700 tokens (7700 in the messages, ...)" (code context_length_exceeded)
#  llama-cpp-python (raw): "Requested tokens (7700) exceed context window of 2048"
#  llama.cpp llama-server: "the request exceeds the available context size, try increasing it"
#    (type exceed_context_size_error, with n_ctx and n_prompt_tokens fields)
_CONTEXT = re.compile(
    r"context[ _](length|window|size)|n_ctx|maximum context|too many tokens|"
    r"prompt is too long|input is too long|exceeds? the (available )?context",
    re.IGNORECASE,
)
_N_CTX = (
    re.compile(r"maximum context length is (\d+)", re.IGNORECASE),
    re.compile(r"context window of (\d+)", re.IGNORECASE),
    re.compile(r"\"n_ctx\"\s*:\s*(\d+)"),
    re.compile(r"context (?:size|length) (?:of|is) (\d+)", re.IGNORECASE),
)
_PROMPT_TOKENS = (
    re.compile(r"\((\d+) in the messages", re.IGNORECASE),
    re.compile(r"requested tokens \((\d+)\)", re.IGNORECASE),
    re.compile(r"\"n_prompt_tokens\"\s*:\s*(\d+)"),
    re.compile(r"messages resulted in (\d+) tokens", re.IGNORECASE),
)
# Errors that name the structured-output request itself: the response_format field, its type,
# the schema or the grammar built from it. A 500 that says so is a rejection, not a crash to
# retry (llama-cpp-python answers an unknown response_format type with a 500).
_DIALECT = re.compile(
    r"response_format|json_schema|json_object|response format|structured output|"
    r"guided_json|guided decoding|\bgrammar\b|\bschema\b",
    re.IGNORECASE,
)
DIALECT_STATUSES = frozenset({400, 422, 500, 501})


@dataclass(frozen=True)
class ErrorReading:
    """What an error reply says."""

    kind: ErrorKind
    n_ctx: int | None = None  # the context size, where the error states it
    prompt_tokens: int | None = None  # the prompt's length in tokens, where stated


def read_error(status: int, text: str) -> ErrorReading:
    """Classify an error reply by its status and body text."""
    if (status in DIALECT_STATUSES or status == 413) and _CONTEXT.search(text):
        n_ctx, prompt_tokens = _first_int(_N_CTX, text), _first_int(_PROMPT_TOKENS, text)
        return ErrorReading("context", n_ctx, prompt_tokens)
    if status in DIALECT_STATUSES and _DIALECT.search(text):
        return ErrorReading("dialect")
    return ErrorReading("other")


def _first_int(patterns: tuple[re.Pattern[str], ...], text: str) -> int | None:
    for pattern in patterns:
        match = pattern.search(text)
        if match:
            return int(match.group(1))
    return None


def error_text(raw: bytes, limit: int = 2000) -> str:
    """The readable part of an error body: ``error.message`` plus the other ``error`` fields
    (llama-server puts ``n_ctx`` there), or the raw text."""
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):
        return raw[:limit].decode("utf-8", errors="replace")
    error = data.get("error", data) if isinstance(data, dict) else data
    if isinstance(error, dict):
        message = str(error.get("message", ""))
        rest = {k: v for k, v in error.items() if k != "message" and isinstance(v, str | int)}
        return (message + (" " + json.dumps(rest) if rest else ""))[:limit]
    return str(error)[:limit]


# ---------------------------------------------------------------------- what an endpoint takes


@dataclass
class Endpoint:
    """What was learned of one (base URL, model): the dialect that worked, the context size."""

    dialect: Dialect | None = None
    n_ctx: int | None = None
    chars_per_token: float | None = None  # measured from an error that gave the prompt's tokens


class EndpointMemory:
    """Per-endpoint knowledge shared by every planner of the process (thread-safe), so that a
    service pays for finding the dialect once, not once per episode."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._known: dict[tuple[str, str], Endpoint] = {}

    def get(self, base_url: str, model: str) -> Endpoint:
        """A copy of what is known (empty when nothing is)."""
        with self._lock:
            known = self._known.get((base_url.rstrip("/"), model))
            return Endpoint(**vars(known)) if known is not None else Endpoint()

    def update(self, base_url: str, model: str, **changes: Any) -> None:
        with self._lock:
            known = self._known.setdefault((base_url.rstrip("/"), model), Endpoint())
            for name, value in changes.items():
                setattr(known, name, value)

    def forget(self) -> None:
        with self._lock:
            self._known.clear()


ENDPOINTS = EndpointMemory()
