"""Service instances and their leases: who is alive to finish the episodes it owns.

Every running service beats its row (``owner`` = ``host:pid:instance``, see
:func:`hybrid_agent.store.episodes.new_owner`) every ``lease_s / 3`` seconds. An instance whose
beat is older than ``lease_s`` is gone — killed, its container replaced, its host lost — and any
other instance sharing the database fails the episodes it left ``queued`` or ``running``
(:meth:`EpisodeRepository.fail_abandoned`). That works across hosts and across restarts that
change the host name, where a process-id check cannot. Times are the instances' own clocks, as
for job heartbeats, so their clocks must agree to well within a lease.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy import delete, select, update
from sqlalchemy.exc import IntegrityError

from hybrid_agent.store.db import Store
from hybrid_agent.store.rows import InstanceRow, utcnow


class InstanceRepository:
    def __init__(self, store: Store) -> None:
        self.store = store

    def beat(self, owner: str, *, now: datetime | None = None) -> None:
        """Renew ``owner``'s lease (creating its row on the first beat)."""
        now = now or utcnow()
        with self.store.begin() as s:
            query = update(InstanceRow).where(InstanceRow.owner == owner)
            if s.execute(query.values(heartbeat_at=now)).rowcount:  # type: ignore[attr-defined]
                return
        try:
            with self.store.begin() as s:
                s.add(InstanceRow(owner=owner, started_at=now, heartbeat_at=now))
        except IntegrityError:  # a beat of the same owner from another thread got there first
            self.beat(owner, now=now)

    def leave(self, owner: str) -> None:
        """End ``owner``'s lease at a clean shutdown."""
        with self.store.begin() as s:
            s.execute(delete(InstanceRow).where(InstanceRow.owner == owner))

    def alive(self, *, lease_s: float, now: datetime | None = None) -> set[str]:
        """The owners whose lease is current."""
        since = (now or utcnow()) - timedelta(seconds=lease_s)
        with self.store.read() as s:
            return set(
                s.scalars(select(InstanceRow.owner).where(InstanceRow.heartbeat_at >= since))
            )

    def forget_expired(self, *, lease_s: float, now: datetime | None = None) -> int:
        """Delete rows whose lease ran out long ago (ten leases): they only show history."""
        before = (now or utcnow()) - timedelta(seconds=10 * lease_s)
        with self.store.begin() as s:
            result = s.execute(delete(InstanceRow).where(InstanceRow.heartbeat_at < before))
            return int(result.rowcount)  # type: ignore[attr-defined]
