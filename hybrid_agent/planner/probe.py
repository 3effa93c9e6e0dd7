"""Probe an OpenAI-compatible endpoint the way the LLM planner will use it.

:func:`probe` answers, in order: is it reachable and does it list the model; how large is the
model's context (where the server says: llama.cpp's ``/props``, vLLM's ``max_model_len`` in
``/v1/models``, Ollama's ``/api/show``); which structured-output dialects it accepts (one
strategy call pinned to each, no retries); and, in the first dialect that works, one call per
answer kind with its outcome, latency and tokens. Every call goes through :class:`LLMPlanner`
itself, so what the probe reports is what the planner will do. ``hybrid-agent planner check``
prints the report (:mod:`.check_command`, which also builds the inputs the calls send:
:class:`ProbeInputs`, from an env the planner package does not import).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from hybrid_agent.config import PlannerSettings, redact
from hybrid_agent.contracts import Dialect, EpisodeDigest, PlannerCall, PlanningContext, TaskInfo
from hybrid_agent.planner.dialects import DIALECTS
from hybrid_agent.planner.llm import LLMPlanner
from hybrid_agent.planner.rules import RulesPlanner


@dataclass(frozen=True)
class ProbeInputs:
    """What the probe's calls send: a strategy context, a task and a digest of one env."""

    ctx: PlanningContext
    task: TaskInfo
    digest: EpisodeDigest


@dataclass
class DialectResult:
    dialect: Dialect
    accepted: bool  # the server took the request (the answer may still have been invalid)
    call: PlannerCall


@dataclass
class ProbeReport:
    base_url: str
    model: str
    reachable: bool = False
    models: list[str] = field(default_factory=list)  # what GET /models lists
    problem: str | None = None  # why the probe stopped early
    n_ctx: int | None = None
    n_ctx_source: str | None = None
    dialects: list[DialectResult] = field(default_factory=list)
    calls: list[PlannerCall] = field(default_factory=list)  # one per answer kind

    @property
    def model_listed(self) -> bool:
        return self.model in self.models

    @property
    def dialect(self) -> Dialect | None:
        """The first dialect the server accepted (what ``auto`` will settle on)."""
        return next((d.dialect for d in self.dialects if d.accepted), None)

    def settings(self) -> dict[str, str]:
        """The environment settings to use for this endpoint."""
        out = {
            "HYBRID_AGENT_PLANNER__KIND": "llm",
            "HYBRID_AGENT_PLANNER__BASE_URL": self.base_url,
            "HYBRID_AGENT_PLANNER__MODEL": self.model,
        }
        if self.dialect is not None and self.dialect != DIALECTS[0]:
            out["HYBRID_AGENT_PLANNER__DIALECT"] = self.dialect  # skip the rejected ones
        if self.n_ctx is not None:
            out["HYBRID_AGENT_PLANNER__CONTEXT_TOKENS"] = str(self.n_ctx)
        slowest = max((c.latency_ms for c in self.calls), default=0.0) / 1000.0
        if slowest > 0:
            # room for a slower moment than this one: 3x the slowest answer, at least 10 s
            out["HYBRID_AGENT_PLANNER__TIMEOUT_S"] = f"{max(10.0, 3 * slowest):.0f}"
            out["HYBRID_AGENT_PLANNER__DEADLINE_S"] = f"{max(2.0, 2 * slowest):.0f}"
        return out


def probe(settings: PlannerSettings, inputs: ProbeInputs) -> ProbeReport:
    """Probe ``settings``' endpoint with ``inputs`` (its ``dialect`` setting is ignored: each
    is tried)."""
    report = ProbeReport(base_url=settings.base_url, model=settings.model)
    headers = {}
    if settings.api_key is not None:
        headers["Authorization"] = f"Bearer {settings.api_key.get_secret_value()}"
    with httpx.Client(headers=headers, timeout=min(settings.timeout_s, 30.0)) as client:
        try:
            _list_models(client, report)
        except (httpx.HTTPError, ValueError) as e:
            report.problem = redact(f"unreachable: {type(e).__name__}: {e}", settings.secrets())
            return report
        report.n_ctx, report.n_ctx_source = _context_size(client, settings)
    if settings.context_tokens is not None:
        report.n_ctx, report.n_ctx_source = settings.context_tokens, "planner.context_tokens"
    ctx, task, digest = inputs.ctx, inputs.task, inputs.digest
    for dialect in DIALECTS:
        pinned = settings.model_copy(update={"dialect": dialect, "max_retries": 0})
        planner = LLMPlanner(settings=pinned, rules=RulesPlanner())
        try:
            call = planner.strategy(ctx).call
        finally:
            planner.close()
        report.dialects.append(DialectResult(dialect, _answered(call), call))
    if report.dialect is None:
        report.problem = "no structured-output dialect was accepted"
        return report
    chosen = settings.model_copy(update={"dialect": report.dialect})
    planner = LLMPlanner(settings=chosen, rules=RulesPlanner())
    try:
        report.calls = [
            planner.strategy(ctx).call,
            planner.reward_shaping(task).call,
            planner.curriculum(task).call,
            planner.analyze(digest).call,
        ]
    finally:
        planner.close()
    return report


def _answered(call: PlannerCall) -> bool:
    """Whether the server took the request and answered (validly or not)."""
    if call.outcome != "fallback":
        return True
    return (call.fallback_reason or "").startswith(("invalid:", "refusal:", "bad_response:"))


def _list_models(client: httpx.Client, report: ProbeReport) -> None:
    resp = client.get(report.base_url.rstrip("/") + "/models")
    report.reachable = True
    if resp.status_code != 200:
        report.problem = f"GET /models answered {resp.status_code}"
        return
    data = resp.json().get("data", [])
    report.models = [str(m.get("id")) for m in data if isinstance(m, dict)]


def _context_size(client: httpx.Client, settings: PlannerSettings) -> tuple[int | None, str | None]:
    """The context size where the server states it, and where that was."""
    base = settings.base_url.rstrip("/")
    root = _root(base)
    probes: list[tuple[str, str, dict[str, Any] | None]] = [
        ("GET", root + "/props", None),  # llama.cpp llama-server
        ("GET", base + "/models", None),  # vLLM: max_model_len per model
        ("POST", root + "/api/show", {"model": settings.model}),  # Ollama
    ]
    for method, url, body in probes:
        try:
            resp = client.request(method, url, json=body)
            data = resp.json() if resp.status_code == 200 else None
        except (httpx.HTTPError, ValueError):
            continue
        n_ctx = _n_ctx_in(data, settings.model)
        if n_ctx is not None:
            return n_ctx, f"{method} {urlsplit(url).path}"
    return None, None


def _n_ctx_in(data: Any, model: str) -> int | None:
    if not isinstance(data, dict):
        return None
    settings = data.get("default_generation_settings")
    if isinstance(settings, dict) and isinstance(settings.get("n_ctx"), int):
        return int(settings["n_ctx"])
    for entry in data.get("data", []) if isinstance(data.get("data"), list) else []:
        if (
            isinstance(entry, dict)
            and entry.get("id") == model
            and isinstance(entry.get("max_model_len"), int)
        ):
            return int(entry["max_model_len"])
    # Ollama: num_ctx among the model's parameters, the context it runs with. Not its
    # model_info's context_length: without num_ctx Ollama runs a smaller default context
    # and cuts longer prompts silently, so that number would mislead the trimming.
    for line in str(data.get("parameters", "")).splitlines():
        name, _, value = line.strip().partition(" ")
        if name == "num_ctx" and value.strip().isdigit():
            return int(value.strip())
    return None


def _root(base_url: str) -> str:
    """``http://host:port/v1`` -> ``http://host:port`` (where /props and /api/show live)."""
    parts = urlsplit(base_url)
    path = parts.path.rstrip("/")
    path = path[: -len("/v1")] if path.endswith("/v1") else path
    return urlunsplit((parts.scheme, parts.netloc, path, "", ""))
