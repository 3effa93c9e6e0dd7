"""The Ray backend end to end: a real local Ray (``ray.init(num_cpus=2)``) runs a short job that
reports through the store like a local worker, and registers its model."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
import ray
from db_backends import Databases
from waiting import wait_for

from hybrid_agent.config import Settings, get_settings
from hybrid_agent.store import ModelRegistry, open_store
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.training.ray_backend import RayBackend
from hybrid_agent.training.spec import JobSpec
from hybrid_agent.training.supervisor import JobSupervisor, SupervisorOptions


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def ray_settings(tmp_path: Path, database: Databases) -> Settings:
    data_dir = tmp_path / "data"
    return get_settings(
        data_dir=data_dir,
        database_url=database.url_for(data_dir),
        job_backend="ray",
        torch_threads=1,
    )


def test_ray_backend_runs_a_job_end_to_end(
    local_ray: None, tmp_path: Path, database: Databases
) -> None:
    settings = ray_settings(tmp_path, database)
    store = open_store(settings)
    repo = JobRepository(store)
    spec = JobSpec(
        env_id="CartPole-v1",
        total_steps=1_500,
        config={"learning_starts": 100, "buffer_size": 5_000},
        eval={"every_steps": 500, "episodes": 2},
        model_name="cartpole-on-ray",
    )
    job_id = repo.create(kind=spec.kind, spec=spec.model_dump(mode="json")).id
    supervisor = JobSupervisor(
        store=store, settings=settings, options=SupervisorOptions(poll_s=0.1)
    )
    assert isinstance(supervisor.backend, RayBackend)  # chosen by settings.job_backend
    supervisor.start()
    try:
        # Only a bound on a hang: on a loaded 2-core machine a Ray worker's start and 1,500
        # steps took over 180 s (3 steps/s beside two CPU-bound benchmarks).
        job = wait_for(
            lambda: repo.get(job_id),
            lambda j: j is None or j.status not in ("queued", "running"),
            "the Ray job to finish",
            timeout_s=900,
        )
    finally:
        supervisor.stop()

    assert job is not None
    assert job.status == "succeeded", job.error
    assert job.attempt == 1 and job.progress["step"] == 1_500
    # it ran in a Ray worker process, which reported its pid through the store
    assert job.progress["worker"]["pid"] == job.worker_pid != os.getpid()
    steps = [e.data["step"] for e in repo.record(job_id, types=["metric"])]
    assert steps == [500, 1_000, 1_500]
    model = ModelRegistry(store).get("cartpole-on-ray")
    assert model is not None and model.meta["steps_trained"] == 1_500
    assert model.lineage["job_id"] == job_id
    store.close()


def test_a_ray_worker_killed_mid_job_is_resumed_from_its_checkpoint(
    local_ray: None, tmp_path: Path, database: Databases
) -> None:
    """The Ray worker process dies (SIGKILL, as the OOM killer sends): the task fails, the
    supervisor sees it, and the job resumes from its checkpoint in a new task and finishes."""
    if database.name == "postgresql":
        pytest.skip("run once, on SQLite: what is under test is the Ray backend, not the store")
    settings = ray_settings(tmp_path, database)
    store = open_store(settings)
    repo = JobRepository(store)
    spec = JobSpec(
        env_id="CartPole-v1",
        total_steps=3_000,
        config={"learning_starts": 100, "buffer_size": 5_000},
        eval={"every_steps": 1_000, "episodes": 1},
        checkpoint_every=500,
    )
    job_id = repo.create(kind=spec.kind, spec=spec.model_dump(mode="json")).id
    supervisor = JobSupervisor(
        store=store, settings=settings, options=SupervisorOptions(poll_s=0.1)
    )
    supervisor.start()
    try:
        running = wait_for(
            lambda: repo.get(job_id),
            lambda j: j is not None and j.checkpoint_path is not None and j.worker_pid is not None,
            "a checkpoint of the Ray job",
            timeout_s=900,
        )
        assert running is not None and running.worker_pid is not None
        os.kill(running.worker_pid, signal.SIGKILL)
        job = wait_for(
            lambda: repo.get(job_id),
            lambda j: j is None or j.status not in ("queued", "running"),
            "the resumed Ray job to finish",
            timeout_s=900,
        )
    finally:
        supervisor.stop()
    assert job is not None and job.status == "succeeded", job.error if job else None
    assert job.attempt == 2 and job.progress["step"] == 3_000
    lost = repo.events(job_id, types=["worker_lost"])
    assert len(lost) == 1 and "ray task failed" in lost[0].data["reason"], lost
    resumed = repo.events(job_id, types=["resumed"])
    assert [e.data["attempt"] for e in resumed] == [2] and resumed[0].data["from_step"] > 0
    store.close()
