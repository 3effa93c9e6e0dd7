"""Latency of one ``strategy()`` call: rules planner vs LLM planner against a local stub server.

    python -m benchmarks.planner_latency [--calls-rules 2000] [--calls-llm 300] [--warmup 20]

The LLM side talks real HTTP on loopback to ``tests/openai_stub.py`` (uvicorn in a thread of
this process) which answers instantly with a valid strict-schema reply, so the difference to
rules is the planner's own overhead: prompt and schema building, JSON encoding, one HTTP round
trip, parsing, validation and the input checks. ``llm_cached`` is a replay: every call hits the
reply cache (JSON file read + validation, no HTTP). The context is a Video Pinball low-ball
situation. Each call is timed on its own with ``perf_counter_ns``; milliseconds in the table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import describe, emit_json, log, machine_info, print_table
from hybrid_agent.config import PlannerSettings
from hybrid_agent.contracts import PlanningContext, Strategy
from hybrid_agent.planner import LLMPlanner, RulesPlanner
from hybrid_agent.planner.wire import to_wire

# The stub is a test fixture; reuse it rather than keep a second fake server here.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from openai_stub import OpenAIStub, chat_reply

CTX = PlanningContext(
    env_id="ALE/VideoPinball-v5",
    event="periodic",
    step=1200,
    features={"ball_x": 40.0, "ball_y": 178.0, "left_flipper_y": 48.0, "lives": 2.0},
    lives=2,
    recent_rewards=[0.0] * 32 + [100.0],
    recent_actions={"UP": 40, "LEFT": 30, "NOOP": 30},
    action_names=["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN", "UPFIRE", "RIGHTFIRE", "LEFTFIRE"],
)
ANSWER = Strategy(action_bias={"UP": 0.5, "LEFT": 0.5}, horizon=8, rationale="Ball low, left.")


def time_calls(call: Callable[[], Any], calls: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        call()
    out = []
    for _ in range(calls):
        t0 = time.perf_counter_ns()
        call()
        out.append((time.perf_counter_ns() - t0) / 1e6)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls-rules", type=int, default=2000)
    parser.add_argument("--calls-llm", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=20)
    args = parser.parse_args(argv)

    results: dict[str, dict[str, float]] = {}
    rules = RulesPlanner()
    log(f"rules: {args.calls_rules} calls")
    results["rules"] = describe(
        time_calls(lambda: rules.strategy(CTX), args.calls_rules, args.warmup)
    )

    with OpenAIStub() as stub, tempfile.TemporaryDirectory() as cache_dir:
        stub.default = chat_reply(to_wire(ANSWER))
        settings = PlannerSettings(kind="llm", base_url=stub.base_url, model="stub-model")

        llm = LLMPlanner(settings=settings)
        check = llm.strategy(CTX)
        if check.call.outcome != "ok" or check.value != ANSWER:
            raise RuntimeError(f"the stub's answer was not accepted: {check.call}")
        log(f"llm: {args.calls_llm} calls over HTTP")
        results["llm"] = describe(
            time_calls(lambda: llm.strategy(CTX), args.calls_llm, args.warmup)
        )
        llm.close()

        cached = LLMPlanner(settings=settings, cache_dir=Path(cache_dir))
        cached.strategy(CTX)  # fills the cache; every timed call is a hit
        requests_before = len(stub.requests)
        log(f"llm_cached: {args.calls_llm} calls from the reply cache")
        results["llm_cached"] = describe(
            time_calls(lambda: cached.strategy(CTX), args.calls_llm, args.warmup)
        )
        if len(stub.requests) != requests_before:
            raise RuntimeError("cache replay made HTTP requests")
        cached.close()

    rows = [
        [name, r["n"], r["median"], r["p99"], r["mean"], r["max"]] for name, r in results.items()
    ]
    print_table(
        "strategy() latency, ms (one call at a time; LLM = local stub, instant replies)",
        ["backend", "calls", "median", "p99", "mean", "max"],
        rows,
    )
    added = results["llm"]["median"] - results["rules"]["median"]
    print(f"LLM path adds {added:.3f} ms (median) over rules against the local stub.")
    emit_json(
        {
            "benchmark": "planner_latency",
            "machine": machine_info(),
            "results": results,
            "llm_added_median_ms": added,
            "llm_added_p99_ms": results["llm"]["p99"] - results["rules"]["p99"],
        }
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
