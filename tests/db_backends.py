"""The databases tests run on: a SQLite file per data directory, or a throwaway PostgreSQL.

``tests/conftest.py`` runs the store, API and jobs test modules once per backend (ids
``[sqlite]`` and ``[postgresql]``). The PostgreSQL backend starts one cluster per test session
with the server binaries of Debian's ``postgresql`` package (``initdb`` and ``pg_ctl`` from
``/usr/lib/postgresql/<version>/bin``, or from ``PATH``):

- in a fresh temporary directory, listening only on a Unix socket in that directory (no TCP
  port: nothing to collide with, nothing reachable from elsewhere), ``trust`` authentication
  for the superuser ``hybrid``;
- run as the ``postgres`` account when the tests run as root (the server refuses to run as
  root; Debian's package creates that account, else ``nobody`` is used), as the current user
  otherwise;
- durability off (``fsync``, ``synchronous_commit``, ``full_page_writes``): a test cluster
  needs no crash safety, and it saves the disk flushes;
- stopped and deleted when the session ends.

Each data directory gets its own database (``CREATE DATABASE``), so tests stay independent the
way they are with one SQLite file per ``tmp_path``; the databases are dropped with their test
module. Without the server binaries or psycopg the PostgreSQL runs skip, saying how to install
what is missing.
"""

from __future__ import annotations

import atexit
import glob
import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

SUPERUSER = "hybrid"
INSTALL_SERVER = (
    "the PostgreSQL server is not installed; install Debian's package with "
    "`apt-get install -y postgresql` (`make test` does it when run as root)"
)
INSTALL_DRIVER = (
    "psycopg is not installed; install the postgres extra: `pip install -e '.[dev,postgres]'`"
)


def _version(bin_dir: str) -> tuple[int, ...]:
    name = Path(bin_dir).parent.name
    return tuple(int(p) for p in name.split(".") if p.isdigit())


def find_server_binaries() -> Path | None:
    """The newest ``.../bin`` holding ``initdb`` and ``pg_ctl``, or None."""
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=_version, reverse=True)
    on_path = shutil.which("initdb")
    if on_path is not None:
        candidates.append(str(Path(on_path).parent))
    for directory in candidates:
        if all((Path(directory) / tool).is_file() for tool in ("initdb", "pg_ctl")):
            return Path(directory)
    return None


def why_no_postgres() -> str | None:
    """Why a PostgreSQL cluster can't be started here (None when it can)."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return INSTALL_DRIVER
    if find_server_binaries() is None:
        return INSTALL_SERVER
    return None


@dataclass
class PostgresCluster:
    """One throwaway PostgreSQL server on a Unix socket under a temporary directory."""

    bin_dir: Path
    root: Path = field(init=False)
    _as: dict[str, Any] = field(default_factory=dict)  # subprocess's user/group, as root
    _counter: itertools.count[int] = field(default_factory=lambda: itertools.count(1))
    _options: str = ""  # the server's command-line settings, for restarts

    def start(self) -> PostgresCluster:
        # A short path: a Unix socket's path is limited to about 100 bytes.
        self.root = Path(tempfile.mkdtemp(prefix="hybrid-agent-pg-", dir="/tmp"))
        if os.geteuid() == 0:  # postgres refuses root: run it as an unprivileged account
            try:
                account = pwd.getpwnam("postgres")
            except KeyError:
                account = pwd.getpwnam("nobody")
            os.chown(self.root, account.pw_uid, account.pw_gid)
            self._as = {"user": account.pw_uid, "group": account.pw_gid, "extra_groups": []}
        atexit.register(self.stop)  # also when the session ends without its teardown
        data = self.root / "data"
        initdb = ["-D", data, "-U", SUPERUSER, "--auth=trust", "-E", "UTF8", "--locale=C"]
        self._run("initdb", *initdb, "--no-sync", "--no-instructions")
        options = " ".join(
            [
                f"-k {self.root}",
                "-c listen_addresses=''",
                "-c fsync=off",
                "-c synchronous_commit=off",
                "-c full_page_writes=off",
                "-c max_connections=300",
            ]
        )
        self._options = options
        self.resume()
        return self

    def pause(self) -> None:
        """Stop the server as an operator would (fast shutdown: open sessions are ended and
        new connections refused), keeping its data for :meth:`resume`."""
        self._run("pg_ctl", "-D", self.root / "data", "-m", "fast", "-w", "-t", "120", "stop")

    def resume(self) -> None:
        """(Re)start the server on its data directory."""
        data, log = self.root / "data", self.root / "server.log"
        self._run("pg_ctl", "-D", data, "-l", log, "-w", "-t", "120", "-o", self._options, "start")

    def _run(self, tool: str, *args: object) -> None:
        command = [str(self.bin_dir / tool), *(str(a) for a in args)]
        done = subprocess.run(
            command, cwd=self.root, capture_output=True, text=True, timeout=180, **self._as
        )
        if done.returncode != 0:
            log = self.root / "server.log"
            tail = log.read_text(errors="replace")[-2000:] if log.is_file() else ""
            raise RuntimeError(
                f"{' '.join(command)} failed ({done.returncode}):\n{done.stdout}{done.stderr}{tail}"
            )

    def url(self, dbname: str) -> str:
        return f"postgresql+psycopg://{SUPERUSER}@/{dbname}?host={quote(str(self.root))}"

    def _admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(host=str(self.root), user=SUPERUSER, dbname="postgres") as conn:
            conn.autocommit = True  # CREATE/DROP DATABASE can't run in a transaction
            conn.execute(sql)  # type: ignore[arg-type]  (our own names, not input)

    def create_database(self) -> str:
        name = f"test_{os.getpid()}_{next(self._counter)}"
        self._admin(f'CREATE DATABASE "{name}"')
        return name

    def drop_database(self, name: str) -> None:
        # FORCE ends the connections a test left open (an engine not yet collected).
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')

    def stop(self) -> None:
        if not hasattr(self, "root") or not self.root.exists():
            return
        if (self.root / "data" / "postmaster.pid").exists():
            try:
                self._run("pg_ctl", "-D", self.root / "data", "-m", "immediate", "-w", "stop")
            except RuntimeError as e:  # still remove the directory, and say what went wrong
                warnings.warn(f"the test PostgreSQL server did not stop: {e}", stacklevel=1)
        shutil.rmtree(self.root, ignore_errors=True)


class SQLiteDatabases:
    """The default: each data directory holds its own SQLite file."""

    name = "sqlite"

    def url_for(self, data_dir: Path) -> str | None:
        return None  # Settings' default, `sqlite:///<data_dir>/hybrid_agent.db`

    def close(self) -> None:
        pass


class PostgresDatabases:
    """A fresh database on ``cluster`` per data directory (the same one when asked again, so a
    test that restarts a server on its data directory finds its data)."""

    name = "postgresql"

    def __init__(self, cluster: PostgresCluster) -> None:
        self.cluster = cluster
        self._by_dir: dict[Path, str] = {}

    def url_for(self, data_dir: Path) -> str | None:
        key = data_dir.resolve()
        if key not in self._by_dir:
            self._by_dir[key] = self.cluster.create_database()
        return self.cluster.url(self._by_dir[key])

    def close(self) -> None:
        for name in self._by_dir.values():
            self.cluster.drop_database(name)
        self._by_dir.clear()


Databases = SQLiteDatabases | PostgresDatabases
_current: Databases = SQLiteDatabases()


def current() -> Databases:
    """The backend of the test module running now (set by conftest's ``database`` fixture);
    ``server_settings_for`` and the ``settings`` fixture take their URL from it."""
    return _current


def use(databases: Databases) -> Databases:
    """Make ``databases`` current; returns the one it replaces."""
    global _current
    previous, _current = _current, databases
    return previous
