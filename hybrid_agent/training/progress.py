"""A running job's link to the store: events, throttled progress, heartbeat and cancel flag.

:class:`StoreSink` is the :class:`~hybrid_agent.training.curriculum.JobSink` a worker hands the
curriculum runner. A background thread beats the job's heartbeat (so the supervisor can tell a
live worker from a dead one even while a long evaluation blocks the training loop) and picks up
a cancel request; ``SIGTERM`` (service shutdown) asks for an interrupt. Either way the runner
stops at its next progress report and writes a checkpoint.

Planner calls are bounded per job: the first :data:`CALL_ROWS` calls of a job (all its
attempts together) are stored one by one, each as a ``planner_calls`` row and a
``planner_call`` event. Past that budget a call is only counted, per ``backend:outcome``
(a strategy with ``every_n=1`` would otherwise write a row and an event on every one of up
to 50M steps). The counts ride on the progress the sink writes anyway (the job row's
``progress["planner_calls"]`` and each ``progress`` event): ``{"stored": n, "folded": m,
"by": {"llm:ok": ...}}``, so ``stored + folded`` is every call the job made up to its
latest progress report. A job thus writes at most ``CALL_ROWS`` rows and ``planner_call``
events, whatever its length.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from hybrid_agent.contracts import PlannerCall
from hybrid_agent.store.jobs import JobRepository
from hybrid_agent.training.curriculum import StopReason

HEARTBEAT_S = 2.0
PROGRESS_EVERY_S = 2.0
HOST = socket.gethostname()
CALL_ROWS = 1000  # planner calls stored one by one per job; the rest are counted


class StoreSink:
    """Writes one attempt's reports to the store; every write names the attempt."""

    def __init__(
        self,
        repo: JobRepository,
        job_id: str,
        attempt: int,
        *,
        heartbeat_s: float = HEARTBEAT_S,
        progress_every_s: float = PROGRESS_EVERY_S,
    ) -> None:
        self.repo = repo
        self.job_id = job_id
        self.attempt = attempt
        self.progress_every_s = progress_every_s
        self.worker = {"host": HOST, "pid": os.getpid()}
        self.checkpoint_step: int | None = None
        self.step = 0  # the latest step reported
        self._stop: StopReason | None = None
        self._last_progress = float("-inf")
        self._latest: dict[str, Any] = {}
        # Earlier attempts' calls count against the job's budget and into its counts.
        self._stored = repo.count_planner_calls(job_id)
        row = repo.get(job_id)
        earlier = (row.progress or {}).get("planner_calls", {}) if row is not None else {}
        self._folded: Counter[str] = Counter(earlier.get("by", {}))
        self._closed = threading.Event()
        self._beat = threading.Thread(
            target=self._heartbeat, args=(heartbeat_s,), name="job-heartbeat", daemon=True
        )
        self._beat.start()

    # ------------------------------------------------------------------ JobSink

    def event(self, type: str, step: int, data: dict[str, Any]) -> None:
        self.step = step
        self.repo.add_event(self.job_id, type, {**data, "step": step, "attempt": self.attempt})

    def progress(self, data: dict[str, Any]) -> None:
        self.step = int(data["step"])
        self._latest = data
        now = time.monotonic()
        if now - self._last_progress >= self.progress_every_s:
            self._last_progress = now
            self.flush_progress()

    def checkpointed(self, path: Path, step: int) -> None:
        self.checkpoint_step = step
        self.repo.set_checkpoint(self.job_id, self.attempt, str(path))

    def stop_requested(self) -> StopReason | None:
        return self._stop

    # ------------------------------------------------------------------ the rest

    def flush_progress(self, **updates: Any) -> None:
        """Write the latest progress (with ``updates``) to the job row and as an event."""
        if not self._latest:
            return
        self._latest = {**self._latest, **updates}
        data = {**self._latest, "checkpoint_step": self.checkpoint_step, "worker": self.worker}
        if self._folded:
            data["planner_calls"] = {
                "stored": self._stored,
                "folded": sum(self._folded.values()),
                "by": dict(self._folded),
            }
        if self.repo.set_progress(self.job_id, self.attempt, data):
            self.event("progress", int(data["step"]), data)

    def interrupt(self) -> None:
        """Stop at the next report (e.g. on SIGTERM); a cancel request wins over this."""
        self._stop = self._stop or "interrupt"

    def planner_call(self, call: PlannerCall) -> None:
        """Record a planner call the job made (at the latest step this sink has seen), or
        count it once the job's budget of stored calls is spent (see the module's doc)."""
        if self._stored >= CALL_ROWS:
            self._folded[f"{call.backend}:{call.outcome}"] += 1
            return
        self._stored += 1
        if call.requested_at_step is None:
            call = call.model_copy(update={"requested_at_step": self.step})
        self.repo.add_planner_call(self.job_id, call)
        self.event("planner_call", self.step, call.model_dump(mode="json"))

    def close(self) -> None:
        self._closed.set()
        self._beat.join(timeout=10)

    def _heartbeat(self, every_s: float) -> None:
        while not self._closed.wait(every_s):
            if not self.repo.heartbeat(self.job_id, self.attempt):
                self.interrupt()  # this attempt no longer owns the job: stop quietly
                continue
            row = self.repo.get(self.job_id)
            if row is not None and row.cancel_requested:
                self._stop = "cancel"
