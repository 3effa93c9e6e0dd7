"""Opening the store: engine, session factory, migrations, artifacts directory.

``open_store(settings)`` is the one way in. It creates the data directory, connects to
``settings.sqlalchemy_url`` (a SQLite file under ``data_dir`` by default; any SQLAlchemy URL,
e.g. PostgreSQL, for several service instances), brings the schema to the newest migration and
returns a :class:`Store`. Worker processes that share the database with a running service pass
``migrate=False``: the service has migrated already, and two processes migrating one SQLite file
at once would race.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from hybrid_agent.config import Settings
from hybrid_agent.store.artifacts import Artifacts

MIGRATIONS_DIR = Path(__file__).with_name("migrations")


def alembic_config(url: str) -> Config:
    """An Alembic config for this package's migrations (no alembic.ini needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(engine: Engine) -> None:
    """Upgrade the database behind ``engine`` to the newest migration."""
    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.begin() as conn:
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


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True)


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
