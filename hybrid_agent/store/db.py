"""Opening the store: engine, session factory, migrations, artifacts directory.

``open_store(settings)`` is the one way in. It creates the data directory, connects to
``settings.sqlalchemy_url`` (a SQLite file under ``data_dir`` by default, for one service
instance; PostgreSQL through psycopg 3 — the ``postgres`` extra — for several instances sharing
one database), brings the schema to the newest migration and returns a :class:`Store`. Worker
processes that share the database with a running service pass ``migrate_schema=False``: the
service has migrated already.

Several instances may start at once on one database: :func:`migrate` holds a lock while it
upgrades (a transaction-scoped advisory lock on PostgreSQL, a lock file beside a SQLite file),
so one instance migrates and the others then find the schema current. A ``postgresql://`` URL
without a driver means psycopg 3 (SQLAlchemy 2.0 would pick psycopg2, not a dependency).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from alembic import command
from alembic.config import Config
from sqlalchemy import Select, create_engine, event, func, select, text
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.orm import Session, sessionmaker

from hybrid_agent.config import Settings
from hybrid_agent.store.artifacts import Artifacts

MIGRATIONS_DIR = Path(__file__).with_name("migrations")
# pg_advisory_xact_lock key held while migrating: any constant that other software sharing the
# database is unlikely to use (the bytes of "hybagmig" as a big-endian int64).
MIGRATION_LOCK = int.from_bytes(b"hybagmig", "big", signed=True)
POSTGRES_EXTRA = "pip install 'hybrid-agent[postgres]'  (or: pip install -e '.[postgres]')"


def alembic_config(url: str) -> Config:
    """An Alembic config for this package's migrations (no alembic.ini needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


# Alembic keeps its migration context in module globals: one migration per process at a time.
_MIGRATING = threading.Lock()


@contextmanager
def _sqlite_file_lock(url: URL) -> Iterator[None]:
    """An exclusive lock on ``<database file>.migrate-lock`` while migrating a SQLite file:
    SQLite has no advisory locks, and its DDL here is not one transaction that would serialise
    two processes migrating one file."""
    database = url.database
    if url.get_backend_name() != "sqlite" or not database or database == ":memory:":
        yield
        return
    try:
        import fcntl
    except ImportError:  # not POSIX: one process at a time is up to the operator
        yield
        return
    with open(f"{database}.migrate-lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def migrate(engine: Engine) -> None:
    """Upgrade the database behind ``engine`` to the newest migration (safe to run from several
    threads, processes or service instances at once)."""
    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with _MIGRATING, _sqlite_file_lock(engine.url), engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            # Two instances starting together would both CREATE TABLE; the second waits here
            # until the first commits, then finds the schema at head. (PostgreSQL runs the DDL
            # in this transaction, so the lock covers all of it.)
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK})
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    # WAL lets the service read while a job worker writes; foreign keys make the cascades real;
    # busy_timeout turns a short write lock into a wait instead of "database is locked".
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.close()


def database_url(url: str) -> URL:
    """``url`` parsed, with ``postgresql://`` meaning psycopg 3 (``postgresql+psycopg://``)."""
    parsed = make_url(url)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def make_engine(url: str) -> Engine:
    parsed = database_url(url)
    if parsed.get_backend_name() == "sqlite":
        engine = create_engine(parsed, connect_args={"check_same_thread": False, "timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    try:
        return create_engine(parsed, pool_pre_ping=True)
    except ModuleNotFoundError as e:
        if parsed.get_backend_name() == "postgresql":
            raise ModuleNotFoundError(
                f"database_url is a PostgreSQL URL but its driver is not installed ({e}); "
                f"install the postgres extra: {POSTGRES_EXTRA}"
            ) from e
        raise


T = TypeVar("T")


@dataclass
class Store:
    """The database (through a session factory) and the artifacts directory."""

    engine: Engine
    sessions: sessionmaker[Session]
    artifacts: Artifacts

    @contextmanager
    def begin(self) -> Iterator[Session]:
        """A session in one transaction: committed on success, rolled back on any error."""
        with self.sessions.begin() as session:
            yield session

    def read(self) -> Session:
        """A session for reads (use as a context manager)."""
        return self.sessions()

    def page(self, query: Select[T], *, limit: int | None, offset: int) -> tuple[list[T], int]:
        """``limit`` rows (None: all) of ``query`` (ordered) from ``offset``, and how many it
        has in all: every paged list the service serves is read through here."""
        count = select(func.count()).select_from(query.order_by(None).subquery())
        with self.read() as s:
            total = s.scalar(count) or 0
            rows = s.scalars(query.limit(limit).offset(offset)).all()
        return list(rows), int(total)

    def close(self) -> None:
        self.engine.dispose()


def open_store(settings: Settings, *, migrate_schema: bool = True) -> Store:
    """Connect to the settings' database, migrate it (unless told not to) and return the store."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.sqlalchemy_url)
    if migrate_schema:
        migrate(engine)
    artifacts = Artifacts(settings.artifacts_dir)
    return Store(
        engine=engine,
        sessions=sessionmaker(engine, expire_on_commit=False),
        artifacts=artifacts,
    )
