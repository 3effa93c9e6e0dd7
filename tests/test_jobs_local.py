"""Jobs on the local backend: real spawned workers, SIGKILL and resume, cancel; and the
supervisor's bookkeeping against a scripted backend (no processes)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from db_backends import Databases
from waiting import wait_for

from hybrid_agent.config import Settings, get_settings
from hybrid_agent.store import JobRow, ModelRegistry, Store, open_store
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.store.rows import utcnow
from hybrid_agent.training.curriculum import RUNNER_STATE_FILE, RunnerState
from hybrid_agent.training.spec import JobSpec
from hybrid_agent.training.supervisor import JobSupervisor, SupervisorOptions

FAST = SupervisorOptions(poll_s=0.1, stale_after_s=5.0, cancel_grace_s=30.0, stop_grace_s=30.0)
# Small CartPole runs: learning starts early, a small replay (checkpoints stay small).
CARTPOLE = {"learning_starts": 200, "buffer_size": 5_000}


@pytest.fixture
def supervisor(store: Store, settings: Settings) -> Iterator[JobSupervisor]:
    sup = JobSupervisor(store=store, settings=settings, options=FAST)
    sup.start()
    yield sup
    sup.stop()


def submit(repo: JobRepository, **spec: Any) -> str:
    job = JobSpec.model_validate(spec)
    return repo.create(kind=job.kind, spec=job.model_dump(mode="json")).id


def finished(repo: JobRepository, job_id: str, timeout_s: float = 180.0) -> JobRow:
    return wait_for(
        lambda: repo.get(job_id),
        lambda j: j is not None and j.status in ("succeeded", "failed", "cancelled"),
        "the job to finish",
        timeout_s,
    )  # type: ignore[return-value]


def types(repo: JobRepository, job_id: str) -> list[str]:
    return [e.type for e in repo.events(job_id) if e.type != "progress"]


# ---------------------------------------------------------------------- real workers


def test_sigkill_mid_job_then_resume_keeps_every_metric_once(
    store: Store, supervisor: JobSupervisor
) -> None:
    repo = JobRepository(store)
    total = 6_000
    job_id = submit(
        repo,
        env_id="CartPole-v1",
        total_steps=total,
        seed=3,
        config=CARTPOLE,
        eval={"every_steps": 250, "episodes": 2},
        checkpoint_every=1_000,
    )
    supervisor.wake()

    # Kill the worker at a moment when attempt 1 has recorded metrics after its newest
    # checkpoint: attempt 2 re-runs those steps, and the job's record must keep them once.
    # SIGSTOP freezes the worker so that what we inspect is what it leaves behind.
    job = wait_for(lambda: repo.get(job_id), lambda j: j is not None and j.worker_pid is not None)
    assert job is not None and job.worker_pid is not None
    pid = job.worker_pid
    while True:
        time.sleep(0.05)
        os.kill(pid, signal.SIGSTOP)
        job = repo.get(job_id)
        assert job is not None and job.status == "running", job.error if job else None
        metrics = [e.data["step"] for e in repo.events(job_id, types=["metric"])]
        if job.checkpoint_path is not None:
            checkpoint_step = RunnerState.load(Path(job.checkpoint_path)).step
            if any(step > checkpoint_step for step in metrics):
                break
        os.kill(pid, signal.SIGCONT)
    os.kill(pid, signal.SIGKILL)  # delivered to a stopped process too

    job = finished(repo, job_id)
    assert job.status == "succeeded", job.error
    assert job.attempt == 2 and job.progress["step"] == total

    lost = repo.events(job_id, types=["worker_lost"])
    assert len(lost) == 1 and "SIGKILL" in lost[0].data["reason"]
    resumed = repo.events(job_id, types=["resumed"])
    assert [(e.data["attempt"], e.data["from_step"]) for e in resumed] == [(2, checkpoint_step)]

    record = [e.data["step"] for e in repo.record(job_id, types=["metric"])]
    assert record == list(range(250, total + 1, 250))  # each step once, none missing
    raw = [e.data["step"] for e in repo.events(job_id, types=["metric"])]
    assert len(raw) > len(record)  # attempt 1's post-checkpoint metrics exist, superseded
    kept = repo.record(job_id, ["metric"])
    assert all((e.data["attempt"] == 1) == (e.data["step"] <= checkpoint_step) for e in kept)

    assert job.checkpoint_path is not None
    checkpoints = Path(job.checkpoint_path).parent.parent
    assert [p.name for p in checkpoints.iterdir()] == ["attempt_2"]  # attempt 1's are pruned
    model = ModelRegistry(store).get(job.model_name or "")
    assert model is not None and model.meta["steps_trained"] == total
    assert model.lineage["job_id"] == job_id and model.metrics["steps"] == total


def test_cancel_stops_the_worker_and_keeps_the_last_checkpoint(
    store: Store, supervisor: JobSupervisor
) -> None:
    from hybrid_agent.executor.dqn import DQN

    repo = JobRepository(store)
    job_id = submit(
        repo,
        env_id="CartPole-v1",
        total_steps=1_000_000,
        config=CARTPOLE,
        eval={"every_steps": 500, "episodes": 1},
        checkpoint_every=500,
    )
    supervisor.wake()
    wait_for(lambda: repo.get(job_id), lambda j: j is not None and j.checkpoint_path is not None)
    (_, handle) = supervisor.handles[job_id]
    repo.request_cancel(job_id)

    job = finished(repo, job_id, timeout_s=60)
    assert job.status == "cancelled"
    wait_for(handle.alive, lambda alive: not alive, timeout_s=30)
    assert handle.exit_reason() is None  # it exited by itself, cleanly

    assert job.checkpoint_path is not None
    checkpoint = Path(job.checkpoint_path)
    state = RunnerState.load(checkpoint)
    assert (checkpoint / RUNNER_STATE_FILE).is_file() and 0 < state.step < 1_000_000
    # the checkpoint written on cancel is the newest: it is where the worker stopped
    final = repo.events(job_id, types=["status"])[-1].data
    assert final["status"] == "cancelled" and final["step"] == state.step
    assert DQN.load(checkpoint, resume=True).num_timesteps == state.step
    kinds = types(repo, job_id)
    assert kinds.index("cancel_requested") < len(kinds) - 1 and kinds[-1] == "status"


# ---------------------------------------------------------------------- bookkeeping


class ScriptedHandle:
    def __init__(self) -> None:
        self.running = True
        self.reason: str | None = "worker killed by SIGKILL"
        self.stopped = False

    def alive(self) -> bool:
        return self.running

    def exit_reason(self) -> str | None:
        return self.reason

    def stop(self) -> None:
        self.stopped = True
        self.running = False

    def kill(self) -> None:
        self.running = False


class ScriptedBackend:
    name = "scripted"

    def __init__(self) -> None:
        self.launched: list[tuple[str, int, ScriptedHandle]] = []

    def launch(self, job_id: str, attempt: int, settings_json: str) -> ScriptedHandle:
        assert '"database_url"' in settings_json
        handle = ScriptedHandle()
        self.launched.append((job_id, attempt, handle))
        return handle

    def close(self) -> None:
        pass


def _scripted(store: Store, settings: Settings) -> tuple[JobSupervisor, ScriptedBackend]:
    backend = ScriptedBackend()
    options = SupervisorOptions(poll_s=0.1, stale_after_s=5.0, cancel_grace_s=0.0)
    return JobSupervisor(store=store, settings=settings, backend=backend, options=options), backend


def test_lost_workers_requeue_until_max_attempts_then_fail(
    store: Store, settings: Settings
) -> None:
    sup, backend = _scripted(store, settings)
    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000, max_attempts=2)

    sup.tick()
    assert [(j, a) for j, a, _ in backend.launched] == [(job_id, 1)]
    backend.launched[0][2].running = False  # the worker dies
    sup.tick()  # reaped -> requeued -> launched again
    assert [(j, a) for j, a, _ in backend.launched] == [(job_id, 1), (job_id, 2)]
    assert repo.get(job_id).status == "running"  # type: ignore[union-attr]
    backend.launched[1][2].running = False
    sup.tick()
    job = repo.get(job_id)
    assert job is not None and job.status == "failed" and len(backend.launched) == 2
    assert job.error == "worker lost on attempt 2 of 2: worker killed by SIGKILL"
    statuses = [e.data["status"] for e in repo.events(job_id, types=["status"])]
    assert statuses == ["queued", "running", "queued", "running", "failed"]


def test_concurrency_limit_and_order(store: Store, settings: Settings) -> None:
    sup, backend = _scripted(store, settings)  # settings.max_concurrent_jobs == 1
    repo = JobRepository(store)
    first = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    second = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    sup.tick()
    sup.tick()
    assert [j for j, _, _ in backend.launched] == [first]
    repo.finish(first, "succeeded", attempt=1)
    backend.launched[0][2].running = False
    backend.launched[0][2].reason = None
    sup.tick()
    assert [j for j, _, _ in backend.launched] == [first, second]
    assert repo.get(first).status == "succeeded"  # type: ignore[union-attr]


def test_a_stale_job_nobody_owns_is_resumed(store: Store, settings: Settings) -> None:
    """What a restarted service finds: `running` jobs whose worker died with the old service."""
    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    assert repo.claim(job_id) == 1  # the old service's claim; its worker is gone
    sup, backend = _scripted(store, settings)

    sup.tick()  # heartbeat is fresh: maybe a worker that outlived the old service; leave it
    assert backend.launched == [] and repo.get(job_id).status == "running"  # type: ignore[union-attr]

    with store.begin() as s:
        s.get(JobRow, job_id).heartbeat_at = utcnow().replace(year=2000)  # type: ignore[union-attr]
    sup.tick()
    assert [(j, a) for j, a, _ in backend.launched] == [(job_id, 2)]
    lost = repo.events(job_id, types=["worker_lost"])
    assert "no heartbeat" in lost[0].data["reason"]


def test_cancel_of_a_lost_worker_cancels_and_an_ignored_cancel_is_enforced(
    store: Store, settings: Settings
) -> None:
    sup, backend = _scripted(store, settings)
    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    sup.tick()
    handle = backend.launched[0][2]
    repo.request_cancel(job_id)
    sup.tick()  # first sight of the cancel starts the grace period (0 s here)
    sup.tick()
    assert not handle.running  # killed
    sup.tick()
    job = repo.get(job_id)
    assert job is not None and job.status == "cancelled"


def test_cancel_of_a_queued_job_is_immediate(store: Store) -> None:
    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    job = repo.request_cancel(job_id)
    assert job is not None and job.status == "cancelled" and job.finished_at is not None
    assert repo.claim(job_id) is None  # a cancelled job never starts


def test_writes_from_a_superseded_attempt_change_nothing(store: Store) -> None:
    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000)
    assert repo.claim(job_id) == 1
    assert repo.requeue(job_id, attempt=1, reason="lost")
    assert repo.claim(job_id) == 2
    assert not repo.set_progress(job_id, 1, {"step": 5})
    assert not repo.finish(job_id, "succeeded", attempt=1)
    assert not repo.heartbeat(job_id, 1)
    assert repo.heartbeat(job_id, 2)
    job = repo.get(job_id)
    assert job is not None and job.status == "running" and job.progress == {}


def test_event_seq_is_dense_under_concurrent_writers(store: Store) -> None:
    import threading

    repo = JobRepository(store)
    job_id = submit(repo, env_id="CartPole-v1", total_steps=1_000)

    def write(n: int) -> None:
        for i in range(25):
            repo.add_event(job_id, "test", {"writer": n, "i": i})

    threads = [threading.Thread(target=write, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seqs = [e.seq for e in repo.events(job_id)]
    assert seqs == list(range(1, 102))  # the "queued" status event + 100


def test_racing_supervisors_claim_each_job_exactly_once(settings: Settings) -> None:
    # Four stores (own engines and connections, as four service instances have) claim the same
    # queued jobs at once: every job goes to exactly one of them, as attempt 1.
    import threading

    stores = [open_store(settings) for _ in range(4)]
    repo = JobRepository(stores[0])
    job_ids = [submit(repo, env_id="CartPole-v1", total_steps=1_000) for _ in range(12)]
    start = threading.Barrier(len(stores))
    wins: list[tuple[str, int]] = []
    errors: list[BaseException] = []

    def claim_all(store: Store) -> None:
        start.wait()
        mine = JobRepository(store)
        try:
            for job_id in job_ids:
                attempt = mine.claim(job_id)
                if attempt is not None:
                    wins.append((job_id, attempt))
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=claim_all, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    try:
        assert errors == []
        assert sorted(wins) == sorted((job_id, 1) for job_id in job_ids)
        for job_id in job_ids:
            statuses = [e.data for e in repo.events(job_id, types=["status"])]
            assert statuses == [{"status": "queued"}, {"status": "running", "attempt": 1}]
            assert [e.seq for e in repo.events(job_id)] == [1, 2]
    finally:
        for s in stores:
            s.close()


def test_train_command_runs_a_curriculum_file_through_the_job_system(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    database: Databases,
) -> None:
    import json

    from hybrid_agent.cli import main

    stages = [
        {"name": "short", "env_overrides": {"max_episode_steps": 100}, "budget_steps": 600},
        {"name": "full", "budget_steps": 600},
    ]
    curriculum = tmp_path / "curriculum.json"
    curriculum.write_text(json.dumps({"stages": stages}))
    monkeypatch.setenv("HYBRID_AGENT_DATA_DIR", str(tmp_path / "cli-data"))
    url = database.url_for(tmp_path / "cli-data")
    if url is not None:
        monkeypatch.setenv("HYBRID_AGENT_DATABASE_URL", url)
    monkeypatch.setenv("HYBRID_AGENT_TORCH_THREADS", "1")
    argv = ["train", "--preset", "cartpole", "--set", "learning_starts=100"]
    argv += ["--set", "buffer_size=5000", "--total-steps", "1000"]
    argv += ["--curriculum", str(curriculum), "--backend", "local", "--model-name", "cli-model"]
    assert main(argv) == 0
    assert "model 'cli-model' registered" in capsys.readouterr().out

    settings = get_settings()
    store = open_store(settings)
    try:
        model = ModelRegistry(store).get("cli-model")
        assert model is not None and model.meta["steps_trained"] == 1_000
        assert [s["name"] for s in model.lineage["curriculum"]] == ["short", "full"]
        assert model.lineage["config"]["schedule"]["learning_starts"] == 100
        # the total budget cut the second stage short
        assert [(t["to_stage"], t["step"], t["reason"]) for t in model.lineage["transitions"]] == [
            ("full", 600, "budget"),
            (None, 1_000, "total_steps"),
        ]
    finally:
        store.close()


def test_workers_get_the_planner_key_but_not_the_http_api_keys(tmp_path: Path) -> None:
    from hybrid_agent.training.worker import settings_to_json

    api_key, llm_key = "http-api-key-0123456789", "sk-llm-key-0123456789"
    settings = get_settings(
        data_dir=tmp_path / "data", api_keys=[api_key], planner={"api_key": llm_key}
    )
    sent = settings_to_json(settings)
    assert api_key not in sent
    assert llm_key in sent  # an LLM planner in the job needs it
    received = Settings.model_validate_json(sent)
    assert received.api_keys == []
    assert received.planner.api_key is not None
    assert received.planner.api_key.get_secret_value() == llm_key


def test_failed_job_error_text_is_scrubbed_of_secrets(
    tmp_path: Path, monkeypatch: Any, database: Databases
) -> None:
    from hybrid_agent.training import worker

    llm_key = "sk-llm-key-0123456789"
    settings = get_settings(
        data_dir=tmp_path / "data",
        database_url=database.url_for(tmp_path / "data"),
        planner={"api_key": llm_key, "base_url": "http://user:url-password-42@127.0.0.1:1/v1"},
    )
    store = open_store(settings)
    repo = JobRepository(store)
    spec = JobSpec(env_id="CartPole-v1", total_steps=100)
    job = repo.create(kind="train", spec=spec.model_dump(mode="json"))
    attempt = repo.claim(job.id)
    assert attempt is not None

    def leak(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError(f"endpoint said: bad key {llm_key}; url-password-42; Bearer tok123")

    monkeypatch.setattr(worker, "_run", leak)
    assert worker.run_job(store, settings, job.id, attempt) is None
    row = repo.get(job.id)
    assert row is not None and row.status == "failed" and row.error is not None
    assert "endpoint said" in row.error
    for secret in (llm_key, "url-password-42", "tok123"):
        assert secret not in row.error
    store.close()
