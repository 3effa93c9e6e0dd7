"""Episodes in the store: rows for metadata, ``.npz`` files for per-step arrays, a video file.

Lifecycle: :meth:`EpisodeRepository.create` (``queued``) -> :meth:`mark_running` ->
:meth:`complete` (``succeeded``) or :meth:`fail`. ``complete`` writes the files into a staging
directory, renames it into place, then commits the row, its strategy timeline and its planner
calls in one transaction; if that transaction fails the directory is removed again, so a
crash leaves either a whole episode or none (a directory without a succeeded row is an orphan
that :meth:`recover` deletes).
"""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import asdict, dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select, update

from hybrid_agent.contracts import STEP_ARRAYS, EpisodeRecord, PlannerCall, Strategy, StrategyChange
from hybrid_agent.store.artifacts import read_npz, write_npz
from hybrid_agent.store.db import Store
from hybrid_agent.store.instances import InstanceRepository
from hybrid_agent.store.rows import (
    EpisodeRow,
    PlannerCallRow,
    StrategyChangeRow,
    is_id,
    matchable,
    new_id,
    utcnow,
)

KIND = "episodes"
STEPS_FILE = "steps.npz"
FEATURES_FILE = "features.npz"


def new_owner() -> str:
    """A runner's identity for EpisodeRow.owner: ``host:pid:instance``.

    Lets a restarted service tell its own interrupted episodes from episodes that another live
    instance (another process, or another app in this process) is still running.
    """
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


OWNER = new_owner()  # the default owner: this process


# PlannerCall fields that have a column (all of them today; a field added to PlannerCall later
# is dropped here until a migration adds its column).
_CALL_COLUMNS = [k for k in PlannerCall.model_fields if k in PlannerCallRow.__table__.columns]


@dataclass(frozen=True)
class VideoFile:
    """An encoded video to store with an episode."""

    name: str  # e.g. "video.gif"; a fixed name chosen by the service, never by a client
    data: bytes


def planner_call_row(call: PlannerCall, seq: int) -> PlannerCallRow:
    """A row for ``call`` (the caller sets ``episode_id`` or ``job_id``)."""
    fields = call.model_dump()
    return PlannerCallRow(seq=seq, **{k: fields[k] for k in _CALL_COLUMNS if k in fields})


def planner_call_from_row(row: PlannerCallRow) -> PlannerCall:
    return PlannerCall.model_validate({k: getattr(row, k) for k in _CALL_COLUMNS})


def _owner_gone(owner: str | None, current: str, alive: set[str] | None) -> bool:
    """Whether the runner recorded in ``owner`` is known to be gone.

    ``alive``: the owners whose lease is current (None: leases unknown). Without leases only
    this host can be judged: an earlier app in this process, or a process that has exited.
    """
    if owner is None:
        return True
    if alive is not None and owner not in alive:
        return True
    host, _, rest = owner.partition(":")
    pid_text = rest.partition(":")[0]
    if host != socket.gethostname() or not pid_text.isdigit():
        return False
    if int(pid_text) == os.getpid():
        # Another app in this process: with leases it is alive (checked above) — two apps
        # may run side by side — else presumed an earlier one.
        return alive is None and owner != current
    try:
        os.kill(int(pid_text), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


class EpisodeRepository:
    def __init__(self, store: Store) -> None:
        self.store = store

    # ------------------------------------------------------------------ writes

    def create(self, *, owner: str = OWNER, **fields: Any) -> EpisodeRow:
        """Insert a ``queued`` episode with the accepted request's fields; return the row."""
        row = EpisodeRow(id=new_id(), status="queued", owner=owner, **fields)
        with self.store.begin() as s:
            s.add(row)
        return row

    def mark_running(self, episode_id: str) -> None:
        with self.store.begin() as s:
            s.execute(
                update(EpisodeRow)
                .where(EpisodeRow.id == episode_id)
                .values(status="running", started_at=utcnow())
            )

    def cancel(self, episode_id: str) -> bool:
        """``queued``/``running`` -> ``cancelled``; False if it had already finished."""
        with self.store.begin() as s:
            result = s.execute(
                update(EpisodeRow)
                .where(EpisodeRow.id == episode_id, EpisodeRow.status.in_(("queued", "running")))
                .values(status="cancelled", error="cancelled", finished_at=utcnow())
            )
            return bool(result.rowcount)  # type: ignore[attr-defined]

    def fail(self, episode_id: str, error: str) -> None:
        with self.store.begin() as s:
            s.execute(
                update(EpisodeRow)
                .where(EpisodeRow.id == episode_id)
                .values(status="failed", error=error[:4000], finished_at=utcnow())
            )

    def complete(
        self, episode_id: str, record: EpisodeRecord, *, video: VideoFile | None = None
    ) -> EpisodeRow:
        """Store ``record`` (files, then one transaction); the row becomes ``succeeded``."""
        artifacts = self.store.artifacts
        with artifacts.staged(KIND, episode_id) as staging:
            with artifacts.writing(staging / STEPS_FILE):
                write_npz(staging / STEPS_FILE, record.steps)
            with artifacts.writing(staging / FEATURES_FILE):
                write_npz(staging / FEATURES_FILE, record.features)
            if video is not None:
                path = staging / Path(video.name).name
                with artifacts.writing(path):
                    path.write_bytes(video.data)
        try:
            with self.store.begin() as s:
                row = s.get_one(EpisodeRow, episode_id)
                row.status = "succeeded"
                row.finished_at = utcnow()
                row.raw_return = record.raw_return
                row.shaped_return = record.shaped_return
                row.length = record.length
                row.lives_lost = record.lives_lost
                look = record.lookahead
                row.lookahead_stats = asdict(look) if look is not None else None
                row.terminated = record.terminated
                row.truncated = record.truncated
                row.untrained = record.untrained_executor
                row.action_names = list(record.action_names)
                row.feature_names = list(record.features)
                row.artifacts = artifacts.relative(artifacts.dir_for(KIND, episode_id))
                row.video_file = Path(video.name).name if video is not None else None
                row.planner_calls = [
                    planner_call_row(c, i) for i, c in enumerate(record.planner_calls)
                ]
                row.strategies = [
                    StrategyChangeRow(
                        seq=i,
                        step=c.step,
                        requested_at_step=c.requested_at_step,
                        source=c.source,
                        latency_ms=c.latency_ms,
                        strategy=c.strategy.model_dump(mode="json"),
                    )
                    for i, c in enumerate(record.strategies)
                ]
        except BaseException:
            artifacts.remove(KIND, episode_id)
            raise
        return row

    def fail_abandoned(self, *, owner: str = OWNER, lease_s: float | None = None) -> int:
        """Fail the ``queued``/``running`` episodes whose runner is gone; returns how many.

        A runner is gone when it is this process's earlier app, a dead process on this host,
        or — with ``lease_s`` — an instance whose lease has run out (store/instances.py): the
        last is what finds an instance on another host, or one whose container was replaced.
        ``owner``'s own episodes are never touched.
        """
        alive = InstanceRepository(self.store).alive(lease_s=lease_s) if lease_s else None
        with self.store.begin() as s:
            rows = s.scalars(
                select(EpisodeRow).where(EpisodeRow.status.in_(("queued", "running")))
            ).all()
            gone = [r for r in rows if r.owner != owner and _owner_gone(r.owner, owner, alive)]
            for r in gone:
                r.status = "failed"
                r.error = "interrupted: the service stopped before the episode finished"
                r.finished_at = utcnow()
        return len(gone)

    def fail_unheld(self, *, owner: str, held: set[str], older_than_s: float) -> list[str]:
        """Fail ``owner``'s own ``queued``/``running`` episodes that no worker of it holds
        (``held``) and that were created over ``older_than_s`` ago; returns their ids.

        What it finds are episodes whose worker ended without a last write landing (its
        thread died, or the store was down when it finished): work of a live instance that
        no one runs any more, which the recovery of other instances' work never touches.
        """
        cutoff = utcnow() - timedelta(seconds=older_than_s)
        with self.store.begin() as s:
            rows = s.scalars(
                select(EpisodeRow).where(
                    EpisodeRow.owner == owner,
                    EpisodeRow.status.in_(("queued", "running")),
                    EpisodeRow.created_at < cutoff,
                )
            ).all()
            stale = [r for r in rows if r.id not in held]
            for r in stale:
                r.status = "failed"
                r.error = "stranded: no worker of this instance was running it any more"
                r.finished_at = utcnow()
        return [r.id for r in stale]

    def recover(
        self, *, owner: str = OWNER, lease_s: float | None = None, orphan_age_s: float = 3600.0
    ) -> tuple[int, list[str]]:
        """After a restart: :meth:`fail_abandoned`, then delete orphaned directories.

        Returns the number of episodes marked failed and the names of directories removed.
        """
        failed = self.fail_abandoned(owner=owner, lease_s=lease_s)

        def referenced(episode_id: str) -> bool:
            with self.store.read() as s:
                status = s.scalar(select(EpisodeRow.status).where(EpisodeRow.id == episode_id))
            return status == "succeeded"

        removed = self.store.artifacts.remove_orphans(KIND, referenced, older_than_s=orphan_age_s)
        return failed, removed

    # ------------------------------------------------------------------ reads

    def get(self, episode_id: str) -> EpisodeRow | None:
        if not is_id(episode_id):  # no such row; and PostgreSQL refuses some strings (NUL)
            return None
        with self.store.read() as s:
            return s.get(EpisodeRow, episode_id)

    def find(
        self,
        *,
        env_id: str | None = None,
        model: str | None = None,
        planner: str | None = None,
        status: str | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> tuple[list[EpisodeRow], int]:
        """Newest first; returns one page and the total number matching the filters."""
        if not matchable(env_id, model, planner, status):
            return [], 0
        filters = [
            col == value
            for col, value in (
                (EpisodeRow.env_id, env_id),
                (EpisodeRow.model, model),
                (EpisodeRow.planner, planner),
                (EpisodeRow.status, status),
            )
            if value is not None
        ]
        query = select(EpisodeRow).where(*filters)
        query = query.order_by(EpisodeRow.created_at.desc(), EpisodeRow.id)
        return self.store.page(query, limit=limit, offset=offset)

    def planner_calls(self, episode_id: str) -> list[PlannerCall]:
        return self.planner_calls_page(episode_id, limit=None, offset=0)[0]

    def planner_calls_page(
        self, episode_id: str, *, limit: int | None, offset: int
    ) -> tuple[list[PlannerCall], int]:
        """``limit`` (None: all) of the episode's planner calls from ``offset``, and the total."""
        query = select(PlannerCallRow).where(PlannerCallRow.episode_id == episode_id)
        rows, total = self.store.page(
            query.order_by(PlannerCallRow.seq), limit=limit, offset=offset
        )
        return [planner_call_from_row(r) for r in rows], total

    def strategies(self, episode_id: str) -> list[StrategyChange]:
        return self.strategies_page(episode_id, limit=None, offset=0)[0]

    def strategies_page(
        self, episode_id: str, *, limit: int | None, offset: int
    ) -> tuple[list[StrategyChange], int]:
        """``limit`` (None: all) of the episode's strategy changes from ``offset``, and the
        total."""
        query = select(StrategyChangeRow).where(StrategyChangeRow.episode_id == episode_id)
        rows, total = self.store.page(
            query.order_by(StrategyChangeRow.seq), limit=limit, offset=offset
        )
        changes = [
            StrategyChange(
                step=r.step,
                strategy=Strategy.model_validate(r.strategy),
                source=r.source,
                requested_at_step=r.requested_at_step,
                latency_ms=r.latency_ms,
            )
            for r in rows
        ]
        return changes, total

    def _dir(self, row: EpisodeRow) -> Path:
        if row.status != "succeeded" or row.artifacts is None:
            raise LookupError(f"episode {row.id} has no stored arrays (status {row.status})")
        return self.store.artifacts.resolve(row.artifacts)

    def arrays(self, row: EpisodeRow) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The per-step arrays and the feature timelines of a succeeded episode."""
        directory = self._dir(row)
        steps = read_npz(directory / STEPS_FILE)
        features = read_npz(directory / FEATURES_FILE)
        return {k: steps[k] for k in STEP_ARRAYS}, features

    def video_path(self, row: EpisodeRow) -> Path | None:
        if row.video_file is None:
            return None
        return self._dir(row) / row.video_file

    def load_record(self, episode_id: str) -> EpisodeRecord:
        """The stored episode as an :class:`EpisodeRecord` (without frames).

        Raises ``KeyError`` for an unknown id and ``LookupError`` if it hasn't succeeded.
        """
        row = self.get(episode_id)
        if row is None:
            raise KeyError(episode_id)
        steps, features = self.arrays(row)
        return EpisodeRecord(
            env_id=row.env_id,
            model=row.model,
            planner=row.planner,
            seed=row.seed,
            steps=steps,
            features=features,
            action_names=list(row.action_names),
            terminated=bool(row.terminated),
            truncated=bool(row.truncated),
            strategies=self.strategies(episode_id),
            planner_calls=self.planner_calls(episode_id),
            untrained_executor=row.untrained,
        )
