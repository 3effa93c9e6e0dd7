"""The Ray backend (``[ray]`` extra): each job attempt as a Ray task on a cluster.

The task is the same :func:`hybrid_agent.training.worker.main` the local backend spawns; it
reports through the store, like a local worker. So every node must reach the service's database
(``database_url``: PostgreSQL for a real cluster; the default SQLite file works when Ray runs on
the service's machine) and its ``data_dir`` (checkpoints and models; a shared filesystem on a
multi-node cluster). Ray's own task retries are off: a lost worker is the supervisor's to
resume from the job's checkpoint, the same as with local processes.
"""

from __future__ import annotations

from typing import Any

from hybrid_agent.training import worker

MISSING = "the Ray backend needs the [ray] extra: pip install 'hybrid-agent[ray]'"


def _ray() -> Any:
    try:
        import ray
    except ImportError as e:
        raise RuntimeError(MISSING) from e
    return ray


class RayHandle:
    def __init__(self, ref: Any) -> None:
        self.ref = ref
        self._reason: str | None = None
        self._done = False

    def alive(self) -> bool:
        if self._done:
            return False
        ray = _ray()
        ready, _ = ray.wait([self.ref], timeout=0)
        if not ready:
            return True
        self._done = True
        try:
            ray.get(self.ref)
        except Exception as e:  # the task died (worker crash, node loss, cancel)
            self._reason = f"ray task failed: {type(e).__name__}: {e}"[:500]
        return False

    def exit_reason(self) -> str | None:
        return self._reason

    def stop(self) -> None:
        # Interrupts the task; the job stays `running`, and resumes from its last checkpoint.
        _ray().cancel(self.ref)

    def kill(self) -> None:
        _ray().cancel(self.ref, force=True)


class RayBackend:
    name = "ray"

    def __init__(self, *, address: str | None = None, num_cpus: float = 1.0) -> None:
        ray = _ray()
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            ray.init(address=address)
        self._task = ray.remote(worker.main).options(num_cpus=num_cpus, max_retries=0)

    def launch(self, job_id: str, attempt: int, settings_json: str) -> RayHandle:
        return RayHandle(self._task.remote(job_id, attempt, settings_json, sigterm=False))

    def close(self) -> None:
        if self._owns_ray:
            _ray().shutdown()
