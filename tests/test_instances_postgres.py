"""Two ``hybrid-agent serve`` processes sharing one PostgreSQL database and one data directory.

Real subprocesses, started at the same moment (so they migrate and register the shipped models
at once), each with its own job supervisor and episode runner. They must behave as one service:
both list every episode; each queued job runs exactly once; a job whose worker is killed is
resumed by exactly one of them; and when one instance is killed outright, the other fails the
episode it was running (its lease runs out) and resumes its job (its heartbeat stops). Every
wait is for a condition, with a generous deadline; nothing depends on how fast anything runs.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from db_backends import PostgresCluster
from waiting import wait_for

from hybrid_agent.config import get_settings
from hybrid_agent.store import Store, open_store
from hybrid_agent.store.jobs import JobRepository

REPO = Path(__file__).resolve().parents[1]
LEASE_S = 10  # instance lease of the test servers (the default is 30 s)
STALE_S = 15  # when a job without a heartbeat is lost (the default is 30 s)
SMALL = {"learning_starts": 100, "buffer_size": 5_000}
LONG_JOB = {
    "env_id": "CartPole-v1",
    "total_steps": 1_000_000,  # far more than any test lets it run
    "config": SMALL,
    "eval": {"every_steps": 500, "episodes": 1},
    "checkpoint_every": 500,
}


@dataclass
class Instance:
    name: str
    process: subprocess.Popen[bytes]
    client: httpx.Client
    log: Path

    def log_tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:] if self.log.exists() else ""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _start(name: str, data_dir: Path, url: str, logs: Path) -> Instance:
    port = _free_port()
    env = {
        **{k: v for k, v in os.environ.items() if not k.startswith("HYBRID_AGENT_")},
        "HYBRID_AGENT_DATABASE_URL": url,
        "HYBRID_AGENT_DATA_DIR": str(data_dir),
        "HYBRID_AGENT_TORCH_THREADS": "1",
        "HYBRID_AGENT_INSTANCE_LEASE_S": str(LEASE_S),
        "HYBRID_AGENT_JOB_STALE_AFTER_S": str(STALE_S),
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(REPO),
    }
    log = logs / f"{name}.log"
    command = [sys.executable, "-m", "api.cli", "serve", "--port", str(port)]
    with log.open("wb") as out:
        process = subprocess.Popen(
            [*command, "--log-level", "warning"],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: it and its workers, killed at once
        )
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)
    return Instance(name=name, process=process, client=client, log=log)


def _ready(instance: Instance) -> None:
    def fetch() -> int | str:
        if instance.process.poll() is not None:
            raise AssertionError(f"{instance.name} exited:\n{instance.log_tail()}")
        try:
            return instance.client.get("/readyz").status_code
        except httpx.TransportError as e:
            return type(e).__name__

    wait_for(fetch, lambda status: status == 200, f"{instance.name} ready", 180)


def _stop(instance: Instance) -> None:
    instance.client.close()
    if instance.process.poll() is None:
        instance.process.send_signal(signal.SIGTERM)  # checkpoints its workers' jobs
        with suppress(subprocess.TimeoutExpired):
            instance.process.wait(timeout=90)
    with suppress(ProcessLookupError):
        os.killpg(instance.process.pid, signal.SIGKILL)  # workers that outlived it, if any
    instance.process.wait(timeout=30)


@dataclass
class Pair:
    a: Instance
    b: Instance
    store: Store  # the shared database, read directly by the test

    @property
    def both(self) -> tuple[Instance, Instance]:
        return self.a, self.b

    def job(self, job_id: str) -> Any:
        return JobRepository(self.store).get(job_id)

    def statuses(self, job_id: str) -> list[dict[str, Any]]:
        return [e.data for e in JobRepository(self.store).events(job_id, types=["status"])]

    def events(self, job_id: str, type: str) -> list[dict[str, Any]]:
        return [e.data for e in JobRepository(self.store).events(job_id, types=[type])]


@contextmanager
def two_instances(cluster: PostgresCluster, tmp_path: Path) -> Iterator[Pair]:
    url = cluster.url(cluster.create_database())
    data_dir = tmp_path / "data"
    # Started together: both migrate the empty database and register the shipped models at
    # the same moment (the migration lock and the registry's insert race are exercised).
    a, b = (_start(name, data_dir, url, tmp_path) for name in ("a", "b"))
    store: Store | None = None
    try:
        for instance in (a, b):
            _ready(instance)
        store = open_store(get_settings(data_dir=data_dir, database_url=url), migrate_schema=False)
        yield Pair(a=a, b=b, store=store)
    finally:
        for instance in (a, b):
            _stop(instance)
        if store is not None:
            store.close()


@pytest.fixture(scope="module")
def pair(
    postgres_cluster: PostgresCluster, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Pair]:
    with two_instances(postgres_cluster, tmp_path_factory.mktemp("two")) as p:
        yield p


def _post(instance: Instance, path: str, body: dict[str, Any]) -> dict[str, Any]:
    r = instance.client.post(path, json=body)
    assert r.status_code in (201, 202), r.text
    out: dict[str, Any] = r.json()
    return out


def _get(instance: Instance, path: str, **params: Any) -> Any:
    r = instance.client.get(path, params=params)
    assert r.status_code == 200, r.text
    return r.json()


def _worker_parent(pid: int) -> int | None:
    """The parent process id of ``pid`` (None once it has exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


# ---------------------------------------------------------------------- one service


def test_both_instances_list_every_episode(pair: Pair) -> None:
    spec = {"env_id": "CartPole-v1", "max_steps": 40, "planner": None}
    ids = {
        inst.name: [_post(inst, "/v1/episodes", {**spec, "seed": seed})["id"] for seed in (1, 2)]
        for inst in pair.both
    }
    every = {episode_id for mine in ids.values() for episode_id in mine}
    for reader in pair.both:  # each instance sees the other's episodes finish
        for episode_id in every:
            wait_for(
                lambda eid=episode_id, r=reader: _get(r, f"/v1/episodes/{eid}")["status"],
                lambda status: status == "succeeded",
                f"episode {episode_id} succeeded, read through {reader.name}",
                180,
            )
        listed = _get(reader, "/v1/episodes", limit=500)
        assert {e["id"] for e in listed["items"]} == every and listed["total"] == len(every)
    # Arrays written by one instance are read through the other (one data directory).
    first = ids["a"][0]
    steps = _get(pair.b, f"/v1/episodes/{first}/steps")
    assert len(steps["actions"]) == _get(pair.a, f"/v1/episodes/{first}")["length"] > 0


def test_each_queued_job_runs_exactly_once(pair: Pair) -> None:
    spec = {"env_id": "CartPole-v1", "total_steps": 200, "config": SMALL}
    job_ids = [_post(inst, "/v1/jobs", spec)["id"] for inst in (pair.a, pair.b, pair.a)]
    for job_id in job_ids:
        wait_for(
            lambda jid=job_id: pair.job(jid).status,
            lambda status: status not in ("queued", "running"),
            f"job {job_id} finished",
            300,
        )
    for job_id in job_ids:
        job = pair.job(job_id)
        assert job.status == "succeeded", job.error
        assert job.attempt == 1  # claimed once, by one instance
        assert [s["status"] for s in pair.statuses(job_id)] == ["queued", "running", "succeeded"]
        assert pair.events(job_id, "worker_lost") == []
        for reader in pair.both:
            assert _get(reader, f"/v1/jobs/{job_id}")["status"] == "succeeded"


def test_a_killed_worker_is_resumed_by_exactly_one_instance(pair: Pair) -> None:
    job_id = _post(pair.a, "/v1/jobs", LONG_JOB)["id"]
    job = wait_for(
        lambda: pair.job(job_id),
        lambda j: j.worker_pid is not None and j.checkpoint_path is not None,
        "the job running with a checkpoint",
        300,
    )
    assert job.status == "running" and job.attempt == 1
    os.kill(job.worker_pid, signal.SIGKILL)

    # Its instance sees the worker die and requeues the job; both supervisors then race for
    # it and exactly one claims attempt 2, which resumes from the checkpoint.
    resumed = wait_for(
        lambda: pair.job(job_id),
        lambda j: j.attempt == 2 and j.status == "running" and j.worker_pid is not None,
        "attempt 2 running",
        300,
    )
    wait_for(lambda: pair.events(job_id, "resumed"), lambda r: len(r) == 1, "resumed", 300)
    assert pair.b.client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
    done = wait_for(
        lambda: pair.job(job_id),
        lambda j: j.status not in ("queued", "running"),
        "the job cancelled",
        180,
    )
    assert done.status == "cancelled" and done.attempt == 2
    statuses = pair.statuses(job_id)
    assert [s["status"] for s in statuses] == [
        "queued",
        "running",
        "queued",
        "running",
        "cancelled",
    ]
    assert [s.get("attempt") for s in statuses if s["status"] == "running"] == [1, 2]
    (lost,) = pair.events(job_id, "worker_lost")
    assert lost["attempt"] == 1 and "SIGKILL" in lost["reason"]
    (event,) = pair.events(job_id, "resumed")
    assert event["attempt"] == 2 and event["from_step"] > 0
    assert resumed.worker_pid != job.worker_pid


# ---------------------------------------------------------------------- one instance dies


def test_an_instance_killed_outright_is_recovered_by_the_other(
    postgres_cluster: PostgresCluster, tmp_path: Path
) -> None:
    with two_instances(postgres_cluster, tmp_path) as p:
        job_id = _post(p.a, "/v1/jobs", LONG_JOB)["id"]
        job = wait_for(
            lambda: p.job(job_id),
            lambda j: j.worker_pid is not None and j.checkpoint_path is not None,
            "the job running with a checkpoint",
            300,
        )
        # Whichever instance claimed the job is the one to kill, with an episode of its own.
        parent = _worker_parent(job.worker_pid)
        doomed, survivor = (p.a, p.b) if parent == p.a.process.pid else (p.b, p.a)
        assert parent == doomed.process.pid
        spec = {"env_id": "ALE/VideoPinball-v5", "max_steps": 200_000, "seed": 3}
        episode_id = _post(doomed, "/v1/episodes", spec)["id"]
        wait_for(
            lambda: _get(survivor, f"/v1/episodes/{episode_id}")["status"],
            lambda status: status == "running",
            "the episode running",
            180,
        )
        os.killpg(doomed.process.pid, signal.SIGKILL)  # the service and its worker: no shutdown
        doomed.process.wait(timeout=60)

        # Its lease runs out: the survivor fails the episode it can never finish...
        episode = wait_for(
            lambda: _get(survivor, f"/v1/episodes/{episode_id}"),
            lambda e: e["status"] != "running",
            "the dead instance's episode failed",
            10 * LEASE_S,
        )
        assert episode["status"] == "failed" and "interrupted" in episode["error"]
        # ...and its job's heartbeat stops: the survivor requeues it and resumes it.
        wait_for(
            lambda: p.job(job_id),
            lambda j: j.attempt == 2 and j.status == "running",
            "attempt 2 running on the survivor",
            300,
        )
        wait_for(lambda: p.events(job_id, "resumed"), lambda r: len(r) == 1, "resumed", 300)
        resumed = p.job(job_id)
        assert _worker_parent(resumed.worker_pid) == survivor.process.pid
        assert survivor.client.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
        done = wait_for(
            lambda: p.job(job_id), lambda j: j.status == "cancelled", "the job cancelled", 180
        )
        assert done.attempt == 2
        (lost,) = p.events(job_id, "worker_lost")
        assert lost["attempt"] == 1 and "no heartbeat" in lost["reason"]
