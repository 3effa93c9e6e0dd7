"""What "the store is unavailable" means, how writers wait for it, and how an instance finds its
own stranded episodes (hybrid_agent/store/errors.py; the real outage is
tests/test_outage_postgres.py)."""

from __future__ import annotations

import sqlite3
import threading
from datetime import timedelta
from pathlib import Path

import pytest
from server_fixture import run_server, server_settings_for
from sqlalchemy import exc as sa
from sqlalchemy import update

from hybrid_agent.config import get_settings
from hybrid_agent.store import EpisodeRepository, EpisodeRow, open_store, utcnow
from hybrid_agent.store import errors as store_errors
from hybrid_agent.store.errors import StoreUnavailable, retrying, unavailable


class FakePgError(Exception):
    """Stands for psycopg.OperationalError (its module is not sqlite3)."""


def operational(orig: Exception) -> sa.OperationalError:
    return sa.OperationalError("SELECT 1", {}, orig)


@pytest.mark.parametrize(
    ("error", "expected"),
    [
        (operational(sqlite3.OperationalError("database is locked")), True),
        (operational(sqlite3.OperationalError("disk I/O error")), True),
        (operational(sqlite3.OperationalError("no such table: episodes")), False),
        (operational(FakePgError("terminating connection due to administrator command")), True),
        (sa.TimeoutError("QueuePool limit of size 5 overflow 10 reached"), True),
        (
            sa.IntegrityError("INSERT", {}, sqlite3.IntegrityError("UNIQUE constraint failed")),
            False,
        ),
        (ValueError("no"), False),
        (StoreUnavailable("gone for 120 s"), True),
    ],
)
def test_what_counts_as_the_store_being_unavailable(error: Exception, expected: bool) -> None:
    assert unavailable(error) is expected


@pytest.fixture(autouse=True)
def _no_waiting(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store_errors, "FIRST_WAIT_S", 0.001)


def test_a_write_is_retried_through_an_outage() -> None:
    tries = []

    def write() -> str:
        tries.append(1)
        if len(tries) < 3:
            raise operational(FakePgError("connection refused"))
        return "written"

    assert retrying(write, what="test", for_s=60) == "written" and len(tries) == 3


def test_a_bad_statement_is_not_retried() -> None:
    tries = []

    def write() -> None:
        tries.append(1)
        raise operational(sqlite3.OperationalError("no such column: x"))

    with pytest.raises(sa.OperationalError):
        retrying(write, what="test", for_s=60)
    assert len(tries) == 1


def test_past_its_bound_a_write_gives_up_saying_for_how_long() -> None:
    def write() -> None:
        raise operational(FakePgError("connection refused"))

    with pytest.raises(StoreUnavailable, match=r"episode x: complete: the store was unavailable"):
        retrying(write, what="episode x: complete", for_s=0.0)


def test_a_stopping_service_stops_waiting() -> None:
    stop = threading.Event()
    stop.set()

    def write() -> None:
        raise operational(FakePgError("connection refused"))

    with pytest.raises(sa.OperationalError):
        retrying(write, what="test", for_s=60, stop=stop)


def test_own_episodes_no_worker_holds_are_failed(tmp_path: Path) -> None:
    store = open_store(get_settings(data_dir=tmp_path))
    repo = EpisodeRepository(store)
    fields = {
        "env_id": "CartPole-v1",
        "seed": 0,
        "spec": {},
        "action_names": ["LEFT", "RIGHT"],
        "planner": "none",
        "planner_mode": "none",
        "every_n": 100,
    }
    held = repo.create(owner="me", **fields)
    stranded = repo.create(owner="me", **fields)
    fresh = repo.create(owner="me", **fields)
    others = repo.create(owner="someone-else", **fields)
    old = utcnow() - timedelta(minutes=10)
    with store.begin() as s:
        s.execute(
            update(EpisodeRow)
            .where(EpisodeRow.id.in_([held.id, stranded.id, others.id]))
            .values(created_at=old)
        )
    repo.mark_running(stranded.id)
    failed = repo.fail_unheld(owner="me", held={held.id}, older_than_s=60)
    assert failed == [stranded.id]
    status = {e: repo.get(e).status for e in (held.id, stranded.id, fresh.id, others.id)}  # type: ignore[union-attr]
    assert status == {
        held.id: "queued",
        stranded.id: "failed",
        fresh.id: "queued",  # just accepted: its worker may not have it yet
        others.id: "queued",  # another instance's: its own lease decides
    }
    assert "stranded" in (repo.get(stranded.id).error or "")  # type: ignore[union-attr]
    store.close()


def test_a_locked_sqlite_database_is_a_503_with_retry_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def locked(*args: object, **kwargs: object) -> None:
        raise operational(sqlite3.OperationalError("database is locked"))

    with run_server(server_settings_for(tmp_path)) as live:
        monkeypatch.setattr(EpisodeRepository, "find", locked)
        r = live.client.get("/v1/episodes")
    assert r.status_code == 503 and r.headers["retry-after"] == str(store_errors.RETRY_AFTER_S)
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["type"].endswith("store-unavailable")
