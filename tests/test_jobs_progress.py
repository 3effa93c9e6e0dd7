"""A job's StoreSink: how many planner calls a job may store one by one, and the counts of
the rest (runs on SQLite and PostgreSQL)."""

from __future__ import annotations

from hybrid_agent.contracts import PlannerCall
from hybrid_agent.store import Store
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.training.progress import CALL_ROWS, StoreSink

CALLS = 10_000
BUDGET = CALL_ROWS


def test_per_step_planner_calls_past_the_budget_are_counted_not_stored(store: Store) -> None:
    repo = JobRepository(store)
    job = repo.create(kind="train", spec={"env_id": "CartPole-v1", "total_steps": 1000})
    attempt = repo.claim(job.id)
    assert attempt == 1
    call = PlannerCall(capability="strategy", backend="rules", latency_ms=0.1)
    sink = StoreSink(repo, job.id, attempt, progress_every_s=float("inf"))
    try:
        sink.progress({"step": 0})  # the first report is written at once, the rest throttled
        for step in range(CALLS):  # a strategy with every_n=1: a call on every step
            sink.progress({"step": step})
            sink.planner_call(call)
        sink.flush_progress()  # as the worker does at the end
    finally:
        sink.close()

    assert repo.count_planner_calls(job.id) == BUDGET
    events = repo.events(job.id)
    assert sum(e.type == "planner_call" for e in events) == BUDGET
    assert sum(e.type == "progress" for e in events) == 2
    row = repo.get(job.id)
    assert row is not None
    counts = row.progress["planner_calls"]
    folded = CALLS - BUDGET
    assert counts == {"stored": BUDGET, "folded": folded, "by": {"rules:ok": folded}}
    assert counts["stored"] + counts["folded"] == CALLS

    # A later attempt shares the job's budget and goes on counting.
    repo.requeue(job.id, attempt=1, reason="test")
    attempt = repo.claim(job.id)
    assert attempt == 2
    sink = StoreSink(repo, job.id, attempt, progress_every_s=float("inf"))
    try:
        sink.progress({"step": 0})
        sink.planner_call(call.model_copy(update={"outcome": "fallback"}))
        sink.flush_progress()
    finally:
        sink.close()
    assert repo.count_planner_calls(job.id) == BUDGET
    row = repo.get(job.id)
    assert row is not None
    assert row.progress["planner_calls"]["by"] == {"rules:ok": CALLS - BUDGET, "rules:fallback": 1}
