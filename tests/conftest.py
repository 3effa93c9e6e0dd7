"""Shared test fixtures. The machine is small and shared: torch uses one thread in tests.

The store, API and jobs modules (``test_store.py``, ``test_api_*.py``, ``test_jobs_*.py``) run
twice, on SQLite and on a throwaway PostgreSQL cluster (``tests/db_backends.py``): their tests'
ids end in ``[sqlite]`` or ``[postgresql]``. A module-scoped fixture of such a module that
starts a server or opens a store must depend on ``database``, so that it is made once per
backend.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import db_backends
import pytest

from hybrid_agent.config import Settings, get_settings
from hybrid_agent.store import Store, open_store

BOTH_BACKENDS = ("test_store", "test_api_", "test_jobs_")


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    import torch

    torch.set_num_threads(1)
    yield


@pytest.fixture(autouse=True)
def _fresh_endpoint_memory() -> Iterator[None]:
    """What the LLM planner learned of an endpoint (dialect, context) is kept per process and
    keyed by URL; a test's stub may get an earlier test's port, so each test starts afresh."""
    from hybrid_agent.planner.dialects import ENDPOINTS

    ENDPOINTS.forget()
    yield


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if metafunc.module.__name__.startswith(BOTH_BACKENDS):
        # Module scope: each module runs all its SQLite tests, then all its PostgreSQL ones.
        metafunc.parametrize("database", ["sqlite", "postgresql"], indirect=True, scope="module")


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[db_backends.PostgresCluster]:
    """One PostgreSQL server for the session (skips, saying what to install, without one)."""
    reason = db_backends.why_no_postgres()
    if reason is not None:
        pytest.skip(reason)
    bin_dir = db_backends.find_server_binaries()
    assert bin_dir is not None
    cluster = db_backends.PostgresCluster(bin_dir=bin_dir).start()
    yield cluster
    cluster.stop()


@pytest.fixture(autouse=True, scope="module")
def database(request: pytest.FixtureRequest) -> Iterator[db_backends.Databases]:
    """The backend of this module's run: where each data directory's database lives."""
    if getattr(request, "param", "sqlite") == "postgresql":
        backend: db_backends.Databases = db_backends.PostgresDatabases(
            request.getfixturevalue("postgres_cluster")
        )
    else:
        backend = db_backends.SQLiteDatabases()
    previous = db_backends.use(backend)
    yield backend
    db_backends.use(previous)
    backend.close()


@pytest.fixture
def settings(tmp_path: Path, database: db_backends.Databases) -> Settings:
    """Settings with a fresh data directory (artifacts; the SQLite file, or a fresh PostgreSQL
    database) under ``tmp_path``."""
    data_dir = tmp_path / "data"
    return get_settings(data_dir=data_dir, torch_threads=1, database_url=database.url_for(data_dir))


@pytest.fixture
def store(settings: Settings) -> Iterator[Store]:
    """A migrated store over ``settings``' database."""
    s = open_store(settings)
    yield s
    s.close()
