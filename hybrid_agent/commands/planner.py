"""``hybrid-agent planner check``: probe an LLM endpoint and print the settings to use."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

HELP = "LLM planner tools: `planner check` probes an OpenAI-compatible endpoint."
PROBE_ENV = "CartPole-v1"  # small features, two actions: the shortest prompts of any env


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="planner_command", required=True, metavar="SUBCOMMAND")
    check = sub.add_parser(
        "check",
        help="probe an endpoint as the planner will use it",
        description=(
            "Probe an OpenAI-compatible endpoint as the LLM planner will use it: reachable, "
            "model listed, context size, which structured-output dialect works, and one call "
            "per answer kind with its latency and tokens. Prints a table and the settings."
        ),
    )
    check.add_argument("--base-url", required=True, help="e.g. http://127.0.0.1:11434/v1")
    check.add_argument("--model", required=True, help="model name as the server knows it")
    check.add_argument(
        "--api-key", default=None, help="bearer token (default: HYBRID_AGENT_PLANNER__API_KEY)"
    )
    check.add_argument(
        "--timeout-s", type=float, default=None, help="per request (default: the settings')"
    )
    check.add_argument("--json", action="store_true", help="print the report as JSON only")


def run(args: argparse.Namespace) -> int:
    from hybrid_agent.config import PlannerSettings, get_settings
    from hybrid_agent.planner.probe import probe

    updates: dict[str, Any] = {"kind": "llm", "base_url": args.base_url, "model": args.model}
    if args.api_key is not None:
        updates["api_key"] = args.api_key
    if args.timeout_s is not None:
        updates["timeout_s"] = args.timeout_s
    base = get_settings().planner.model_dump()
    try:
        settings = PlannerSettings.model_validate({**base, **updates})
    except ValueError as e:
        print(f"planner check: {e}", file=sys.stderr)
        return 2
    report = probe(settings, probe_inputs())
    if args.json:
        print(json.dumps(_as_json(report)))
    else:
        print(_text(report))
    return 0 if report.problem is None and report.dialect is not None else 1


def probe_inputs() -> Any:
    """The probe's inputs (``ProbeInputs``) for :data:`PROBE_ENV`, as the planner gets them."""
    from hybrid_agent.contracts import EpisodeDigest, PlanningContext
    from hybrid_agent.envs import describer_for, task_info
    from hybrid_agent.planner.probe import ProbeInputs

    task = task_info(PROBE_ENV)
    describer = describer_for(PROBE_ENV)
    ctx = PlanningContext(
        env_id=PROBE_ENV,
        event="episode_start",
        features=dict.fromkeys(describer.feature_names, 0.0),
        feature_ranges=describer.feature_ranges,
        action_names=task.action_names,
        recent_rewards=[1.0] * 16,
    )
    digest = EpisodeDigest(
        env_id=PROBE_ENV,
        episodes=2,
        total_steps=40,
        raw_returns=[20.0, 20.0],
        lengths=[20, 20],
        action_names=task.action_names,
    )
    return ProbeInputs(ctx=ctx, task=task, digest=digest)


def _as_json(report: Any) -> dict[str, Any]:
    return {
        "base_url": report.base_url,
        "model": report.model,
        "reachable": report.reachable,
        "model_listed": report.model_listed,
        "models": report.models,
        "problem": report.problem,
        "n_ctx": report.n_ctx,
        "n_ctx_source": report.n_ctx_source,
        "dialect": report.dialect,
        "dialects": [
            {"dialect": d.dialect, "accepted": d.accepted, **_call(d.call)} for d in report.dialects
        ],
        "calls": [_call(c) for c in report.calls],
        "settings": report.settings(),
    }


def _call(call: Any) -> dict[str, Any]:
    return {
        "capability": call.capability,
        "outcome": call.outcome,
        "latency_ms": round(call.latency_ms, 1),
        "attempts": call.attempts,
        "prompt_tokens": call.prompt_tokens,
        "completion_tokens": call.completion_tokens,
        "reason": call.fallback_reason,
    }


def _text(report: Any) -> str:
    lines = [f"endpoint   {report.base_url}  model {report.model}"]
    lines.append(f"reachable  {'yes' if report.reachable else 'no'}")
    if report.reachable:
        listed = "yes" if report.model_listed else f"no (listed: {', '.join(report.models)})"
        lines.append(f"listed     {listed}")
        where = f" ({report.n_ctx_source})" if report.n_ctx_source else ""
        context = report.n_ctx if report.n_ctx is not None else "not stated (learned from errors)"
        lines.append(f"context    {context}{where}")
    if report.dialects:
        lines += ["", f"{'dialect':<20} {'accepted':<9} {'ms':>8}  detail"]
        for d in report.dialects:
            detail = " ".join((d.call.fallback_reason or d.call.outcome).split())  # one line
            ms = f"{d.call.latency_ms:8.0f}"
            lines.append(f"{d.dialect:<20} {'yes' if d.accepted else 'no':<9} {ms}  {detail[:90]}")
    if report.calls:
        lines += [
            "",
            f"{'answer':<16} {'outcome':<9} {'ms':>8} {'prompt':>7} {'compl.':>7}  detail",
        ]
        for c in report.calls:
            tokens = f"{_n(c.prompt_tokens):>7} {_n(c.completion_tokens):>7}"
            detail = " ".join((c.fallback_reason or "").split())[:80]
            lines.append(
                f"{c.capability:<16} {c.outcome:<9} {c.latency_ms:8.0f} {tokens}  {detail}"
            )
    if report.problem:
        lines += ["", f"problem: {report.problem}"]
    if report.dialect is not None:
        lines += ["", "settings to use:"]
        lines += [f"  {k}={v}" for k, v in report.settings().items()]
    return "\n".join(lines)


def _n(value: int | None) -> str:
    return "-" if value is None else str(value)
