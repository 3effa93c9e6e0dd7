"""The job supervisor: starts queued jobs on a backend, notices lost workers, enforces cancels.

It runs as one thread in the service process (it only launches and watches; training happens
in worker processes or Ray tasks). All job state is in the store, so a restarted service picks
up where the last one stopped:

- ``queued`` jobs start, oldest first, while fewer than ``settings.max_concurrent_jobs`` run
  (a job with a checkpoint resumes from it);
- a worker that exits while its job is still ``running`` (SIGKILL, OOM, crash) is *lost*: its
  job is requeued to resume from its last checkpoint, or failed with the reason once it has
  used ``max_attempts``;
- a ``running`` job that no worker of this supervisor owns (the service restarted) is lost when
  its heartbeat is older than ``stale_after_s`` — a worker that outlived the old service keeps
  beating and is left alone to finish;
- a cancel request the worker hasn't honoured within ``cancel_grace_s`` is enforced by killing
  the worker; the job is ``cancelled`` with its last checkpoint kept.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from hybrid_agent.config import Settings, redact
from hybrid_agent.store import JobRow, Store
from hybrid_agent.store.errors import describe, unavailable
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.training.worker import settings_to_json

log = logging.getLogger(__name__)


class WorkerHandle(Protocol):
    """One running attempt, as its backend sees it."""

    def alive(self) -> bool: ...

    def exit_reason(self) -> str | None:
        """Why a finished worker ended, when that wasn't a clean exit; None if it was."""

    def stop(self) -> None:
        """Ask the worker to checkpoint and exit."""

    def kill(self) -> None: ...


class Backend(Protocol):
    name: str

    def launch(self, job_id: str, attempt: int, settings_json: str) -> WorkerHandle: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class SupervisorOptions:
    poll_s: float = 0.5
    stale_after_s: float = 30.0  # heartbeats come every 2 s
    cancel_grace_s: float = 60.0
    stop_grace_s: float = 30.0


def make_backend(settings: Settings) -> Backend:
    if settings.job_backend == "ray":
        from hybrid_agent.training.ray_backend import RayBackend

        return RayBackend(address=settings.ray_address)
    from hybrid_agent.training.local_backend import LocalBackend

    return LocalBackend()


class JobSupervisor:
    def __init__(
        self,
        *,
        store: Store,
        settings: Settings,
        backend: Backend | None = None,
        options: SupervisorOptions | None = None,
    ) -> None:
        self.repo = JobRepository(store)
        self.settings = settings
        self.backend = backend or make_backend(settings)
        self.options = options or SupervisorOptions()
        self.handles: dict[str, tuple[int, WorkerHandle]] = {}  # job id -> (attempt, handle)
        self._cancel_seen: dict[str, float] = {}
        self._settings_json = settings_to_json(settings)
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="job-supervisor", daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Look at the store now (a job was submitted or cancelled)."""
        self._wake.set()

    def stop(self) -> None:
        """Stop watching; ask own workers to checkpoint and exit, kill those that don't."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        with self._lock:
            handles = list(self.handles.values())
            for _, handle in handles:
                handle.stop()
            deadline = time.monotonic() + self.options.stop_grace_s
            while any(h.alive() for _, h in handles) and time.monotonic() < deadline:
                time.sleep(0.1)
            for _, handle in handles:
                if handle.alive():
                    handle.kill()  # its job stays `running`; the next start finds it stale
            self.handles.clear()
        self.backend.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception as e:  # the loop must survive a passing DB error
                if unavailable(e):  # one line per tick while the database is away
                    log.warning("job supervisor: store unavailable (%s)", describe(e))
                else:
                    log.exception("job supervisor tick failed")
            self._wake.wait(self.options.poll_s)
            self._wake.clear()

    # ------------------------------------------------------------------ one look

    def tick(self) -> None:
        with self._lock:
            self._reap()
            self._reclaim_stale()
            self._enforce_cancels()
            self._start_queued()

    def _reap(self) -> None:
        for job_id, (attempt, handle) in list(self.handles.items()):
            if handle.alive():
                continue
            del self.handles[job_id]
            self._cancel_seen.pop(job_id, None)
            job = self.repo.get(job_id)
            if job is not None and job.status == "running" and job.attempt == attempt:
                self._lost(job, handle.exit_reason() or "worker exited without finishing the job")

    def _reclaim_stale(self) -> None:
        for job in self.repo.stale(older_than_s=self.options.stale_after_s):
            if job.id not in self.handles:
                self._lost(job, f"no heartbeat for over {self.options.stale_after_s:g} s")

    def _lost(self, job: JobRow, reason: str) -> None:
        attempt = job.attempt
        reason = redact(reason, self.settings.secrets())  # a Ray error may quote the task
        self.repo.add_event(job.id, "worker_lost", {"attempt": attempt, "reason": reason})
        max_attempts = int(job.spec.get("max_attempts", 1))
        if job.cancel_requested:
            data = {"reason": reason, "checkpoint": job.checkpoint_path}
            self.repo.finish(job.id, "cancelled", attempt=attempt, data=data)
        elif attempt >= max_attempts:
            error = f"worker lost on attempt {attempt} of {max_attempts}: {reason}"
            self.repo.finish(job.id, "failed", attempt=attempt, error=error)
        else:
            self.repo.requeue(job.id, attempt=attempt, reason=f"worker lost: {reason}")

    def _enforce_cancels(self) -> None:
        now = time.monotonic()
        for job_id, (_, handle) in self.handles.items():
            job = self.repo.get(job_id)
            if job is None or not job.cancel_requested:
                continue
            first = self._cancel_seen.setdefault(job_id, now)
            if now - first > self.options.cancel_grace_s and handle.alive():
                log.warning("job %s ignored its cancel for %.0f s; killing it", job_id, now - first)
                handle.kill()

    def _start_queued(self) -> None:
        running = len(self.repo.with_status("running"))
        for job in self.repo.with_status("queued"):
            if running >= self.settings.max_concurrent_jobs:
                return
            attempt = self.repo.claim(job.id)
            if attempt is None:  # another service instance took it
                continue
            try:
                handle = self.backend.launch(job.id, attempt, self._settings_json)
            except Exception as e:
                log.exception("could not launch job %s", job.id)
                error = redact(f"could not start a worker: {e}", self.settings.secrets())
                self.repo.finish(job.id, "failed", attempt=attempt, error=error)
                continue
            self.handles[job.id] = (attempt, handle)
            running += 1
