"""``/v1/jobs`` through a real uvicorn on loopback: validation, a curriculum job end to end with
server-sent events, cancel conflicts, and a service restart that resumes a running job."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from db_backends import Databases
from fastapi import FastAPI
from server_fixture import LiveServer, poll, run_server, server_settings_for, wait_episode

from api.app import create_app
from hybrid_agent.config import Settings
from hybrid_agent.store import open_store
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.training.curriculum import RunnerState
from hybrid_agent.training.supervisor import SupervisorOptions

PROBLEM = "application/problem+json"
FAST = SupervisorOptions(poll_s=0.1, stale_after_s=5.0)
SMALL = {"learning_starts": 100, "buffer_size": 5_000}


def fast_app(settings: Settings) -> FastAPI:
    app = create_app(settings)
    app.state.job_options = FAST
    return app


@pytest.fixture(scope="module")
def shared_server(
    tmp_path_factory: pytest.TempPathFactory, database: Databases
) -> Iterator[LiveServer]:
    settings = server_settings_for(tmp_path_factory.mktemp("jobs_api"))
    with run_server(settings, app_factory=fast_app) as server:
        yield server


def sse(client: httpx.Client, job_id: str, **headers: str) -> list[dict[str, Any]]:
    """Every event of the stream (it ends after the job's final status), parsed."""
    events: list[dict[str, Any]] = []
    current: dict[str, Any] = {}
    with client.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=180) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("id: "):
                current["id"] = int(line[4:])
            elif line.startswith("event: "):
                current["event"] = line[7:]
            elif line.startswith("data: "):
                current["data"] = json.loads(line[6:])
            elif line == "" and current:
                events.append(current)
                current = {}
    return events


def wait_job(client: httpx.Client, job_id: str, until: Any, timeout_s: float = 180) -> Any:
    return poll(lambda: client.get(f"/v1/jobs/{job_id}").json(), until, timeout_s=timeout_s)


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"env_id": "Nope-v0", "total_steps": 1000}, "body.env_id"),
        ({"env_id": "ALE/Nope-v5", "total_steps": 1000}, "body.env_id"),
        ({"env_id": "CartPole-v1", "total_steps": 10}, "body.total_steps"),
        (
            {"env_id": "CartPole-v1", "total_steps": 1000, "config": {"learning_rate": 5}},
            "body.config.learning_rate",
        ),
        (
            {
                "env_id": "CartPole-v1",
                "total_steps": 1000,
                "config": {"optimisation": {"learning_rate": 5}},
            },
            "body.config.optimisation.learning_rate",
        ),
        (
            {"env_id": "CartPole-v1", "total_steps": 1000, "config": {"lr": 0.1}},
            "body.config.lr",
        ),
        (
            {
                "env_id": "CartPole-v1",
                "total_steps": 1000,
                "reward": {"terms": [{"signal": "action", "weight": 1, "action": "JUMP"}]},
            },
            "body.reward.terms.0.action",
        ),
        (
            {
                "env_id": "CartPole-v1",
                "kind": "curriculum",
                "total_steps": 1000,
                "curriculum": {
                    "stages": [
                        {"name": "a", "budget_steps": 500, "env_overrides": {"goal_velocity": 0.1}}
                    ]
                },
            },
            "body.curriculum.stages.0.env_overrides",
        ),
        (
            {"env_id": "CartPole-v1", "total_steps": 1000, "curriculum": "planner"},
            "body.curriculum",
        ),
        ({"env_id": "CartPole-v1", "total_steps": 1000, "priority": 1}, "body.priority"),
        (  # a removed option (benchmarks/RESULTS.md)
            {"env_id": "CartPole-v1", "total_steps": 1000, "config": {"train_lookahead": True}},
            "body.config.train_lookahead",
        ),
    ],
)
def test_bad_specs_are_422_problems_naming_the_field(
    shared_server: LiveServer, body: dict[str, Any], field: str
) -> None:
    r = shared_server.client.post("/v1/jobs", json=body)
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == 422 and problem["instance"] == "/v1/jobs"
    assert field in [e["field"] for e in problem["errors"]], problem
    assert shared_server.client.get("/v1/jobs").json()["total"] == 0  # nothing stored


def test_curriculum_job_runs_with_sse_in_order_and_registers_its_model(tmp_path: Path) -> None:
    with run_server(server_settings_for(tmp_path), app_factory=fast_app) as server:
        c = server.client
        r = c.post(
            "/v1/jobs",
            json={
                "kind": "curriculum",
                "env_id": "MountainCar-v0",
                "curriculum": "planner",
                "total_steps": 1_500,
                "seed": 1,
                "config": SMALL,
                "eval": {"every_steps": 300, "episodes": 2},
                "model_name": "mc-curriculum",
            },
        )
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/v1/jobs/{job['id']}"
        assert job["status"] in ("queued", "running") and job["kind"] == "curriculum"

        events = sse(c, job["id"])
        seqs = [e["id"] for e in events]
        assert seqs == list(range(1, len(events) + 1))  # in order, none skipped
        assert all(e["data"]["seq"] == e["id"] for e in events)
        assert events[0]["event"] == "status" and events[0]["data"]["status"] == "queued"
        assert events[-1]["event"] == "status" and events[-1]["data"]["status"] == "succeeded"
        steps = [e["data"]["step"] for e in events if e["event"] in ("metric", "progress")]
        assert steps == sorted(steps)  # one attempt: progress only moves forward

        # The rules planner's MountainCar curriculum: shaped -> less_shaping -> raw, each ended
        # by its budget here (40/30/30 % of 1500 steps), recorded with the rule's metric.
        moves = [e["data"] for e in events if e["event"] == "stage_transition"]
        assert [(m["from_stage"], m["to_stage"], m["step"]) for m in moves] == [
            ("shaped", "less_shaping", 600),
            ("less_shaping", "raw", 1_050),
            ("raw", None, 1_500),
        ]
        assert all(m["metric"] == "eval_mean_return" and m["value"] <= -100 for m in moves)
        assert moves[0]["reason"] == "budget" and moves[0]["threshold"] == -180.0
        analyses = [e["data"] for e in events if e["event"] == "stage_analysis"]
        assert [a["finished"] for a in analyses] == ["shaped", "less_shaping"]

        done = c.get(f"/v1/jobs/{job['id']}").json()
        assert done["status"] == "succeeded" and done["model_name"] == "mc-curriculum"
        assert done["progress"]["step"] == 1_500 and len(done["transitions"]) == 3
        record = c.get(f"/v1/jobs/{job['id']}/record").json()
        assert [m["data"]["step"] for m in record["metrics"]] == [300, 600, 900, 1050, 1200, 1500]
        assert done["progress"]["last_eval"] == record["metrics"][-1]["data"]["eval_returns"]
        calls = c.get(f"/v1/jobs/{job['id']}/planner-calls").json()["items"]
        assert [x["capability"] for x in calls] == ["curriculum", "analyze", "analyze"]
        assert all(x["backend"] == "rules" for x in calls)

        model = c.get("/v1/models/mc-curriculum").json()
        assert model["env_id"] == "MountainCar-v0" and model["source"] == "job"
        assert model["steps_trained"] == 1_500
        assert model["lineage"]["job_id"] == job["id"]
        assert [s["name"] for s in model["lineage"]["curriculum"]] == [
            "shaped",
            "less_shaping",
            "raw",
        ]
        assert model["lineage"]["reward_spec"][0]["terms"][0]["signal"] == "potential"

        # Episodes can use the registered executor by name.
        r = c.post(
            "/v1/episodes",
            json={"env_id": "MountainCar-v0", "model": "mc-curriculum", "max_steps": 30, "seed": 0},
        )
        assert r.status_code == 202, r.text
        episode = wait_episode(c, r.json()["id"])
        assert episode["status"] == "succeeded" and episode["model"] == "mc-curriculum"
        assert episode["length"] == 30

        # Last-Event-ID resumes right after the given seq; ?after= does the same.
        tail = sse(c, job["id"], **{"Last-Event-ID": str(seqs[-4])})
        assert [e["id"] for e in tail] == seqs[-3:]
        r = c.get(f"/v1/jobs/{job['id']}/events", params={"after": seqs[-2]})
        assert r.text.count("\n\n") == 1 and f"id: {seqs[-1]}" in r.text

        listed = c.get("/v1/jobs", params={"status": "succeeded"}).json()
        assert listed["total"] == 1 and listed["items"][0]["id"] == job["id"]
        assert c.get("/v1/jobs", params={"status": "running"}).json()["total"] == 0

        r = c.post(f"/v1/jobs/{job['id']}/cancel")
        assert r.status_code == 409 and r.headers["content-type"] == "application/problem+json"
        r = c.get("/v1/jobs/nope")
        assert r.status_code == 404 and r.json()["status"] == 404
        r = c.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": "x"})
        assert r.status_code == 422


def test_a_restarted_service_resumes_the_running_job(tmp_path: Path) -> None:
    settings = server_settings_for(tmp_path)
    spec = {
        "env_id": "CartPole-v1",
        "total_steps": 1_000_000,  # far more than the test lets it run
        "config": SMALL,
        "eval": {"every_steps": 500, "episodes": 1},
        "checkpoint_every": 500,
    }
    with run_server(settings, app_factory=fast_app) as server:
        job_id = server.client.post("/v1/jobs", json=spec).json()["id"]
        wait_job(server.client, job_id, lambda j: j["progress"].get("checkpoint_step"))
    # Shutting down stopped the worker at a checkpoint and put the job back in the queue.
    store = open_store(settings)
    try:
        between = JobRepository(store).get(job_id)
        assert between is not None and between.status == "queued" and between.attempt == 1
        assert between.checkpoint_path is not None
        stopped_at = RunnerState.load(Path(between.checkpoint_path)).step
    finally:
        store.close()
    with run_server(settings, app_factory=fast_app) as server:
        c = server.client
        moving = wait_job(
            c, job_id, lambda j: j["attempt"] == 2 and j["progress"]["step"] > 500 + stopped_at
        )
        assert moving["status"] == "running"
        assert c.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
        done = wait_job(c, job_id, lambda j: j["status"] not in ("queued", "running"), 60)
        assert done["status"] == "cancelled"
        events = sse(c, job_id)
        statuses = [e["data"]["status"] for e in events if e["event"] == "status"]
        assert statuses == ["queued", "running", "queued", "running", "cancelled"]
        resumed = [e["data"] for e in events if e["event"] == "resumed"]
        assert [(r["attempt"], r["from_step"]) for r in resumed] == [(2, stopped_at)]
        record = c.get(f"/v1/jobs/{job_id}/record").json()["metrics"]
        steps = [m["data"]["step"] for m in record]
        assert steps == list(range(500, steps[-1] + 1, 500)) and steps[-1] > stopped_at
        assert {m["data"]["attempt"] for m in record if m["data"]["step"] > stopped_at} == {2}


def test_cancel_over_http_stops_the_job(tmp_path: Path) -> None:
    with run_server(server_settings_for(tmp_path), app_factory=fast_app) as server:
        c = server.client
        spec = {"env_id": "CartPole-v1", "total_steps": 1_000_000, "config": SMALL}
        job_id = c.post("/v1/jobs", json=spec).json()["id"]
        r = c.post(f"/v1/jobs/{job_id}/cancel")
        assert r.status_code == 202
        assert r.json()["status"] == "cancelled" or r.json()["cancel_requested"]
        done = wait_job(c, job_id, lambda j: j["status"] not in ("queued", "running"), 60)
        assert done["status"] == "cancelled" and done["progress"].get("step", 0) < 1_000_000
        final = sse(c, job_id)[-1]
        assert final["event"] == "status" and final["data"]["status"] == "cancelled"
        models = c.get("/v1/models").json()["items"]
        assert all(m["source"] != "job" for m in models)  # a cancelled job registers nothing


def _lines_until_end(client: httpx.Client, url: str, deadline_s: float = 90.0, **kw: Any) -> str:
    """The whole stream; fails if it is still open after ``deadline_s`` (it should end at once)."""
    start = time.monotonic()
    out = []
    with client.stream("GET", url, timeout=60, **kw) as r:
        assert r.status_code == 200, r.read()
        for line in r.iter_lines():
            out.append(line)
            assert time.monotonic() - start < deadline_s, f"stream still open: {out[-5:]}"
    return "\n".join(out)


def test_resuming_past_the_final_event_of_a_finished_job_ends_the_stream(tmp_path: Path) -> None:
    settings = server_settings_for(tmp_path)
    store = open_store(settings)
    repo = JobRepository(store)
    job = repo.create(kind="train", spec={"env_id": "CartPole-v1", "total_steps": 1000})
    repo.request_cancel(job.id)  # queued -> cancelled at once, with its final status event
    final = repo.events(job.id, after=0, limit=100)[-1].seq
    store.close()
    with run_server(settings, app_factory=fast_app) as live:
        url = f"/v1/jobs/{job.id}/events"
        for resume in (final, final + 5, 2**62):
            text = _lines_until_end(live.client, url, headers={"Last-Event-ID": str(resume)})
            assert "id: " not in text
            assert _lines_until_end(live.client, url, params={"after": resume}) == ""
        assert f"id: {final}" in _lines_until_end(live.client, url, params={"after": final - 1})


def test_open_event_streams_are_capped(tmp_path: Path) -> None:
    settings = server_settings_for(tmp_path, max_event_streams=2)
    store = open_store(settings)
    repo = JobRepository(store)
    job = repo.create(kind="train", spec={"env_id": "CartPole-v1", "total_steps": 1000})
    repo.claim(job.id)  # running, heartbeat now: "some worker" has it, so streams stay open
    store.close()

    def app(settings: Settings) -> FastAPI:
        a = create_app(settings)
        a.state.job_options = SupervisorOptions(poll_s=0.1, stale_after_s=3600)
        return a

    with run_server(settings, app_factory=app) as live:
        url = f"{live.base_url}/v1/jobs/{job.id}/events"
        with (
            httpx.Client(timeout=60) as one,
            httpx.Client(timeout=60) as two,
            one.stream("GET", url) as a,
            two.stream("GET", url) as b,
        ):
            assert a.status_code == b.status_code == 200
            lines_a, lines_b = a.iter_lines(), b.iter_lines()  # kept: dropping one disconnects
            assert next(lines_a) == next(lines_b) == "id: 1"  # both are streaming
            with live.client.stream("GET", url) as r:
                assert r.status_code == 429 and r.headers["content-type"] == PROBLEM
                assert int(r.headers["retry-after"]) > 0
                assert r.read() and r.json()["type"].endswith("too-many-streams")

        # Closed streams free their slots (the server notices the disconnect on its next poll).
        def reopened() -> int:
            with live.client.stream("GET", url) as r:
                return r.status_code

        assert poll(reopened, lambda status: status == 200, timeout_s=60) == 200


def test_a_job_may_not_silently_replace_an_existing_model(tmp_path: Path) -> None:
    from server_fixture import write_random_checkpoint

    from hybrid_agent.store import ModelRegistry

    settings = server_settings_for(tmp_path)
    store = open_store(settings)
    path = write_random_checkpoint(tmp_path / "trained", "CartPole-v1")
    registry = ModelRegistry(store)
    registry.register(name="cp-job", path=path, source="job", lineage={"job_id": "a" * 32})
    # The one case allowed: a job-trained model of the same env, replacing asked for.
    assert registry.replace_conflict("cp-job", "CartPole-v1", replace=True) is None
    assert registry.replace_conflict("cp-job", "CartPole-v1", replace=False) is not None
    assert (
        registry.replace_conflict("cp-job", "CartPole-v1", replace=False, job_id="a" * 32) is None
    )
    assert registry.replace_conflict("new-name", "CartPole-v1", replace=False) is None
    store.close()
    base = {"total_steps": 1000}
    with run_server(settings, app_factory=fast_app) as live:
        c = live.client
        for body in (
            {"env_id": "CartPole-v1", "model_name": "cartpole-dqn"},  # the shipped model
            {"env_id": "CartPole-v1", "model_name": "cartpole-dqn", "replace_model": True},
            {"env_id": "CartPole-v1", "model_name": "cp-job"},  # not asked to replace
            {"env_id": "Acrobot-v1", "model_name": "cp-job", "replace_model": True},  # other env
        ):
            r = c.post("/v1/jobs", json={**base, **body})
            assert r.status_code == 409, (body, r.text)
            assert r.headers["content-type"] == PROBLEM
            assert r.json()["errors"][0]["field"] == "body.model_name"
        assert c.get("/v1/jobs").json()["total"] == 0
        assert c.get("/v1/models/cartpole-dqn").json()["source"] == "shipped"


def test_job_queue_is_capped_and_record_and_planner_calls_are_paged(tmp_path: Path) -> None:
    from hybrid_agent.contracts import PlannerCall

    settings = server_settings_for(tmp_path, max_queued_jobs=1, max_concurrent_jobs=1)
    store = open_store(settings)
    repo = JobRepository(store)
    spec = {"env_id": "CartPole-v1", "total_steps": 1000}
    running = repo.create(kind="train", spec=spec)
    repo.claim(running.id)  # "some worker" runs it (fresh heartbeat): the one slot is taken
    for step in range(25):
        repo.add_event(running.id, "metric", {"step": step, "attempt": 1, "loss": 0.5})
    for step in range(7):
        repo.add_planner_call(
            running.id,
            PlannerCall(
                capability="strategy", backend="rules", latency_ms=1.0, requested_at_step=step
            ),
        )
    folded = {"stored": 7, "folded": 5, "by": {"rules:ok": 5}}  # as a StoreSink counts them
    assert repo.set_progress(running.id, 1, {"step": 7, "planner_calls": folded})
    repo.create(kind="train", spec=spec)  # waits for the slot
    store.close()

    def app(settings: Settings) -> FastAPI:
        a = create_app(settings)
        a.state.job_options = SupervisorOptions(poll_s=0.1, stale_after_s=3600)
        return a

    with run_server(settings, app_factory=app) as live:
        c = live.client
        r = c.post("/v1/jobs", json=spec)
        assert r.status_code == 429 and r.headers["content-type"] == PROBLEM
        assert int(r.headers["retry-after"]) > 0
        assert c.get("/v1/jobs").json()["total"] == 2

        steps: list[int] = []
        after: int | None = 0
        pages = 0
        while after is not None:
            page = c.get(f"/v1/jobs/{running.id}/record", params={"after": after, "limit": 10})
            assert page.status_code == 200, page.text
            body = page.json()
            assert len(body["metrics"]) <= 10
            steps += [m["data"]["step"] for m in body["metrics"]]
            after, pages = body["next_after"], pages + 1
        assert steps == list(range(25)) and pages == 3
        assert c.get(f"/v1/jobs/{running.id}/record", params={"limit": 0}).status_code == 422

        calls: list[int] = []
        for offset in range(0, 9, 3):
            page = c.get(
                f"/v1/jobs/{running.id}/planner-calls", params={"limit": 3, "offset": offset}
            ).json()
            assert page["total"] == 7 and len(page["items"]) <= 3 and page["folded"] == 5
            calls += [call["requested_at_step"] for call in page["items"]]
        assert calls == list(range(7))
