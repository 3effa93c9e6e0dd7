"""LLM planner calls in real episodes against a real endpoint: how many the LLM answered.

Plays the shipped executors with the LLM planner (default settings besides the URL and model):
a CartPole episode and a 600-step Video Pinball episode (sync by default), then a failure
analysis of the pinball episode; prints per episode the calls by outcome, the latencies and
the tokens. ``--server-log`` (an access log of the server) adds the requests it answered, to
check that every request sent belongs to a recorded call.

    python -m benchmarks.llm_episodes --base-url http://127.0.0.1:8080/v1 --model tiny

Only the library's public pieces are used, so the same script measures an older commit too
(``PYTHONPATH=<checkout of it> python -m benchmarks.llm_episodes ...``).
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import Counter
from pathlib import Path
from typing import Any

from benchmarks.common import machine_info

SEEDS = {"CartPole-v1": 3, "ALE/VideoPinball-v5": 1}
MAX_STEPS = {"CartPole-v1": None, "ALE/VideoPinball-v5": 600}
MODELS = {"CartPole-v1": "cartpole-dqn", "ALE/VideoPinball-v5": "videopinball-dqn"}


def served(log: Path | None) -> int | None:
    if log is None:
        return None
    return log.read_text(errors="replace").count('"POST /v1/chat/completions ')


def summary(calls: list[Any]) -> dict[str, Any]:
    llm = [c for c in calls if c.backend == "llm"]
    ms = [c.latency_ms for c in llm if c.outcome in ("ok", "repaired")]
    return {
        "calls": len(calls),
        "outcomes": dict(Counter(f"{c.backend}:{c.outcome}" for c in calls)),
        "answered_by_llm": sum(c.outcome in ("ok", "repaired") for c in llm),
        "attempts": sum(c.attempts for c in llm),
        "latency_ms_median": round(statistics.median(ms), 1) if ms else None,
        "latency_ms_max": round(max(ms), 1) if ms else None,
        "prompt_tokens": [c.prompt_tokens for c in llm],
        "completion_tokens": [c.completion_tokens for c in llm],
        "reasons": sorted({(c.fallback_reason or "")[:80] for c in calls if c.fallback_reason}),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--base-url", required=True)
    parser.add_argument("--model", required=True)
    parser.add_argument("--mode", choices=["sync", "async"], default="sync")
    parser.add_argument("--every-n", type=int, default=100)
    parser.add_argument("--server-log", type=Path, default=None)
    args = parser.parse_args()

    from hybrid_agent.agent import HybridAgent
    from hybrid_agent.analysis.report import build_report
    from hybrid_agent.config import PlannerSettings
    from hybrid_agent.contracts import Cadence
    from hybrid_agent.envs import SPACE_OVERRIDES, make_env
    from hybrid_agent.executor.checkpoint import load_executor
    from hybrid_agent.planner import LLMPlanner
    from hybrid_agent.store.models_registry import SHIPPED_MODELS_DIR

    settings = PlannerSettings(kind="llm", base_url=args.base_url, model=args.model)
    out: dict[str, Any] = {"machine": machine_info(), "mode": args.mode, "episodes": {}}
    before = served(args.server_log)
    records = {}
    for env_id, seed in SEEDS.items():
        executor, meta = load_executor(SHIPPED_MODELS_DIR / MODELS[env_id], seed=0)
        planner = LLMPlanner(settings=settings)
        agent = HybridAgent(
            executor=executor,
            env_id=env_id,
            planner=planner,
            cadence=Cadence(every_n=args.every_n, mode=args.mode),
            executor_guided_by=meta.guided_by,
        )
        # the spaces it was trained in (the pinball executor plays without nudges), as served
        overrides: dict[str, Any] = {
            k: v for k, v in meta.env_overrides.items() if k in SPACE_OVERRIDES
        }
        env = make_env(env_id, seed=seed, **overrides)
        try:
            record = agent.run_episode(env, seed=seed, max_steps=MAX_STEPS[env_id])
        finally:
            env.close()
            planner.close()
        records[env_id] = record
        out["episodes"][env_id] = {"length": record.length, **summary(record.planner_calls)}
        print(env_id, json.dumps(out["episodes"][env_id]))
    planner = LLMPlanner(settings=settings)
    try:
        report = build_report([records["ALE/VideoPinball-v5"]], planner=planner)
    finally:
        planner.close()
    out["analysis"] = summary([report.planner_call])
    print("analysis", json.dumps(out["analysis"]))
    after = served(args.server_log)
    if before is not None and after is not None:
        sent = sum(e["attempts"] for e in out["episodes"].values()) + out["analysis"]["attempts"]
        out["requests_served"] = after - before
        out["requests_recorded"] = sent
    print(json.dumps(out))


if __name__ == "__main__":
    main()
