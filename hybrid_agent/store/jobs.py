"""Training jobs in the store: the job row, its append-only events, its planner calls.

Lifecycle: :meth:`JobRepository.create` (``queued``) -> :meth:`claim` (``running``, attempt + 1)
-> :meth:`finish` (``succeeded`` | ``failed`` | ``cancelled``), or :meth:`requeue` (back to
``queued`` after a lost worker or a service shutdown; the next attempt resumes from the job's
checkpoint). Every write a worker makes names its attempt, and a write from an attempt that is
no longer the job's current one changes nothing — a worker presumed dead can't clobber its
successor.

Events carry the global ``step`` and the ``attempt`` that wrote them. When attempt *a* resumes
from a checkpoint at step *s* it records ``resumed`` with ``from_step = s``; records of earlier
attempts after step *s* were re-run by *a* and are superseded. :meth:`record` applies that rule,
so the job's record keeps each step once and loses nothing that a checkpoint covers — without
ever deleting or rewriting a row.
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterable
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from hybrid_agent.contracts import PlannerCall
from hybrid_agent.store.db import Store
from hybrid_agent.store.episodes import planner_call_from_row, planner_call_row
from hybrid_agent.store.rows import JobEventRow, JobRow, PlannerCallRow, is_id, utcnow

ACTIVE = ("queued", "running")
TERMINAL = ("succeeded", "failed", "cancelled")
RECORD_TYPES = ("metric", "stage_started", "stage_transition", "stage_analysis")
# Writers that took the same seq retry together; without a random pause they can collide again
# and again (4 threads on a busy 2-core machine starved one for 20 tries in a row).
_SEQ_RETRIES = 100
_SEQ_BACKOFF_S = 0.002
# The largest seq a job_events row can hold (a 32-bit INTEGER on PostgreSQL). A reader's
# "after" beyond it is clamped: nothing lies beyond either way, and PostgreSQL would refuse a
# larger parameter for the column instead of answering "nothing".
MAX_SEQ = 2**31 - 1


class JobRepository:
    def __init__(self, store: Store) -> None:
        self.store = store

    # ------------------------------------------------------------------ rows

    def create(self, *, kind: str, spec: dict[str, Any], model_name: str | None = None) -> JobRow:
        """A ``queued`` job and its first event, in one transaction."""
        with self.store.begin() as s:
            row = JobRow(kind=kind, spec=spec, status="queued", model_name=model_name)
            s.add(row)
            s.flush()
            _append(s, row.id, "status", {"status": "queued"})
        return row

    def get(self, job_id: str) -> JobRow | None:
        if not is_id(job_id):  # no such row; and PostgreSQL refuses some strings (NUL)
            return None
        with self.store.read() as s:
            return s.get(JobRow, job_id)

    def find(
        self,
        *,
        status: str | None = None,
        kind: str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> tuple[list[JobRow], int]:
        """Jobs newest first, and how many match in all."""
        query = select(JobRow)
        if status is not None:
            query = query.where(JobRow.status == status)
        if kind is not None:
            query = query.where(JobRow.kind == kind)
        query = query.order_by(JobRow.created_at.desc(), JobRow.id)
        return self.store.page(query, limit=limit, offset=offset)

    def with_status(self, *statuses: str) -> list[JobRow]:
        """Jobs in these states, oldest first (the order queued jobs start in)."""
        query = select(JobRow).where(JobRow.status.in_(statuses)).order_by(JobRow.created_at)
        with self.store.read() as s:
            return list(s.scalars(query).all())

    # ------------------------------------------------------------------ lifecycle

    def claim(self, job_id: str) -> int | None:
        """``queued`` -> ``running`` with the next attempt number; None if someone else won.

        One conditional ``UPDATE ... RETURNING``: of several supervisors (threads, processes,
        service instances) claiming one job at once, exactly one gets a row back. On PostgreSQL
        the losers' updates wait for the winner's row lock, then re-check ``status`` and match
        nothing; on SQLite the database's write lock orders them the same way.
        """
        now = utcnow()
        values = {
            "status": "running",
            "attempt": JobRow.attempt + 1,
            "heartbeat_at": now,
            "started_at": func.coalesce(JobRow.started_at, now),
            "worker_pid": None,
        }
        query = (
            update(JobRow)
            .where(JobRow.id == job_id, JobRow.status == "queued")
            .values(**values)
            .returning(JobRow.attempt)
        )
        for _ in range(_SEQ_RETRIES):
            try:
                with self.store.begin() as s:
                    attempt = s.scalar(query)
                    if attempt is None:
                        return None
                    _append(s, job_id, "status", {"status": "running", "attempt": attempt})
                    return int(attempt)
            except IntegrityError:  # (see _append) rolled back whole: nothing was claimed
                continue
        raise RuntimeError(f"job {job_id}: could not append an event after {_SEQ_RETRIES} tries")

    def _update(
        self,
        job_id: str,
        attempt: int | None,
        *,
        statuses: tuple[str, ...] = ACTIVE,
        event: tuple[str, dict[str, Any]] | None = None,
        **values: Any,
    ) -> bool:
        """Update the job if it is in ``statuses`` and ``attempt`` (when given) is still its
        current one; append ``event`` in the same transaction when it was updated."""
        for _ in range(_SEQ_RETRIES):
            try:
                with self.store.begin() as s:
                    if not _set(s, job_id, attempt, statuses, values):
                        return False
                    if event is not None:
                        _append(s, job_id, *event)
                    return True
            except IntegrityError:  # another writer took the seq (see _append)
                continue
        raise RuntimeError(f"job {job_id}: could not append an event after {_SEQ_RETRIES} tries")

    def set_worker(self, job_id: str, attempt: int, pid: int | None) -> bool:
        return self._update(job_id, attempt, worker_pid=pid)

    def heartbeat(self, job_id: str, attempt: int) -> bool:
        """Mark the worker alive; False once this attempt no longer owns the job."""
        return self._update(job_id, attempt, heartbeat_at=utcnow())

    def set_progress(self, job_id: str, attempt: int, progress: dict[str, Any]) -> bool:
        return self._update(job_id, attempt, progress=progress, heartbeat_at=utcnow())

    def set_checkpoint(self, job_id: str, attempt: int, path: str) -> bool:
        return self._update(job_id, attempt, checkpoint_path=path)

    def finish(
        self,
        job_id: str,
        status: str,
        *,
        attempt: int | None = None,
        error: str | None = None,
        model_name: str | None = None,
        data: dict[str, Any] | None = None,
        statuses: tuple[str, ...] = ACTIVE,
    ) -> bool:
        """Move the job to a terminal state with its final ``status`` event (once)."""
        if status not in TERMINAL:
            raise ValueError(f"status {status!r} is not one of {TERMINAL}")
        values: dict[str, Any] = {"status": status, "finished_at": utcnow(), "error": error}
        if model_name is not None:
            values["model_name"] = model_name
        payload = {"status": status, **({"error": error} if error else {}), **(data or {})}
        return self._update(job_id, attempt, statuses=statuses, event=("status", payload), **values)

    def requeue(self, job_id: str, *, attempt: int | None, reason: str) -> bool:
        """Back to ``queued`` so the next attempt resumes from the checkpoint."""
        event = ("status", {"status": "queued", "reason": reason})
        return self._update(job_id, attempt, event=event, status="queued", worker_pid=None)

    def request_cancel(self, job_id: str) -> JobRow | None:
        """Cancel a queued job now; flag a running one (its worker stops and checkpoints)."""
        reason = {"reason": "cancelled before it started"}
        if not self.finish(job_id, "cancelled", data=reason, statuses=("queued",)):
            flagged: tuple[str, dict[str, Any]] = ("cancel_requested", {})
            self._update(job_id, None, statuses=("running",), event=flagged, cancel_requested=True)
        return self.get(job_id)

    def stale(self, *, older_than_s: float, now: datetime | None = None) -> list[JobRow]:
        """Running jobs whose worker hasn't beaten for ``older_than_s`` seconds."""
        limit = (now or utcnow()) - timedelta(seconds=older_than_s)
        query = select(JobRow).where(JobRow.status == "running", JobRow.heartbeat_at < limit)
        with self.store.read() as s:
            return list(s.scalars(query).all())

    # ------------------------------------------------------------------ events

    def add_event(self, job_id: str, type: str, data: dict[str, Any]) -> int:
        """Append an event with the job's next ``seq`` (retrying if another writer took it)."""
        for _ in range(_SEQ_RETRIES):
            try:
                with self.store.begin() as s:
                    return _append(s, job_id, type, data)
            except IntegrityError:
                time.sleep(random.uniform(0.0, _SEQ_BACKOFF_S))
        raise RuntimeError(f"job {job_id}: could not append an event after {_SEQ_RETRIES} tries")

    def events(
        self,
        job_id: str,
        *,
        after: int = 0,
        types: Iterable[str] | None = None,
        limit: int | None = None,
    ) -> list[JobEventRow]:
        after = min(after, MAX_SEQ)
        query = select(JobEventRow).where(JobEventRow.job_id == job_id, JobEventRow.seq > after)
        if types is not None:
            query = query.where(JobEventRow.type.in_(list(types)))
        query = query.order_by(JobEventRow.seq)
        if limit is not None:
            query = query.limit(limit)
        with self.store.read() as s:
            return list(s.scalars(query).all())

    def record(
        self,
        job_id: str,
        types: Iterable[str] = RECORD_TYPES,
        *,
        after: int = 0,
        limit: int | None = None,
    ) -> list[JobEventRow]:
        """The job's record: events of ``types``, minus those a later attempt re-ran; with
        ``after``/``limit``, the first ``limit`` such events after seq ``after``.

        An event written by attempt *a* at step *s* is superseded when some attempt after *a*
        resumed from a checkpoint before *s* (``resumed.from_step < s``).
        """
        wanted = set(types)
        resumes = [
            (int(r.data["attempt"]), int(r.data["from_step"]))
            for r in self.events(job_id, types=("resumed",))
        ]

        def current(row: JobEventRow) -> bool:
            attempt, step = row.data.get("attempt"), row.data.get("step")
            if attempt is None or step is None:
                return True
            return not any(a > attempt and from_step < step for a, from_step in resumes)

        out: list[JobEventRow] = []
        while True:
            rows = self.events(job_id, after=after, types=wanted, limit=limit)
            out += [r for r in rows if current(r)]
            if limit is None or len(out) >= limit or len(rows) < limit:
                return out[:limit]
            after = rows[-1].seq  # some were superseded: read on

    # ------------------------------------------------------------------ planner calls

    def add_planner_call(self, job_id: str, call: PlannerCall) -> None:
        with self.store.begin() as s:
            _lock_job(s, job_id)  # writers of one job take turns for the next seq (see _append)
            last = s.scalar(
                select(func.max(PlannerCallRow.seq)).where(PlannerCallRow.job_id == job_id)
            )
            row = planner_call_row(call, (last or 0) + 1)
            row.job_id = job_id
            s.add(row)

    def count_planner_calls(self, job_id: str) -> int:
        """How many planner calls of the job are stored."""
        where = PlannerCallRow.job_id == job_id
        with self.store.read() as s:
            return int(s.scalar(select(func.count()).select_from(PlannerCallRow).where(where)) or 0)

    def planner_calls_page(
        self, job_id: str, *, limit: int, offset: int
    ) -> tuple[list[PlannerCall], int]:
        """``limit`` planner calls from ``offset`` in order, and how many there are."""
        query = select(PlannerCallRow).where(PlannerCallRow.job_id == job_id)
        rows, total = self.store.page(
            query.order_by(PlannerCallRow.seq), limit=limit, offset=offset
        )
        return [planner_call_from_row(r) for r in rows], total

    def planner_calls(self, job_id: str) -> list[PlannerCall]:
        query = select(PlannerCallRow).where(PlannerCallRow.job_id == job_id)
        with self.store.read() as s:
            rows = s.scalars(query.order_by(PlannerCallRow.seq)).all()
        return [planner_call_from_row(r) for r in rows]


def _set(
    s: Session, job_id: str, attempt: int | None, statuses: tuple[str, ...], values: dict[str, Any]
) -> bool:
    query = update(JobRow).where(JobRow.id == job_id, JobRow.status.in_(statuses))
    if attempt is not None:
        query = query.where(JobRow.attempt == attempt)
    return bool(s.execute(query.values(**values)).rowcount)  # type: ignore[attr-defined]


def _lock_job(s: Session, job_id: str) -> None:
    """Lock the job's row until ``s`` commits (PostgreSQL; SQLite has no row locks)."""
    s.execute(select(JobRow.id).where(JobRow.id == job_id).with_for_update(key_share=True))


def _append(s: Session, job_id: str, type: str, data: dict[str, Any]) -> int:
    """Append an event with the next ``seq`` inside ``s``'s transaction.

    On PostgreSQL the job's row is locked first (``SELECT ... FOR NO KEY UPDATE``), so
    appenders of one job take turns and each reads the newest ``seq``: seqs are handed out in
    commit order, which an event stream resuming after ``Last-Event-ID`` relies on. SQLite has
    no row locks (SQLAlchemy leaves the clause out); there a transaction that has already
    updated the job holds the database's write lock, so its read is current. Should two writers
    still pick one seq, the unique (job_id, seq) constraint turns the loser's flush into an
    IntegrityError and callers retry.
    """
    _lock_job(s, job_id)
    last = s.scalar(select(func.max(JobEventRow.seq)).where(JobEventRow.job_id == job_id))
    seq = (last or 0) + 1
    s.add(JobEventRow(job_id=job_id, seq=seq, type=type, data=data))
    s.flush()
    return seq
