"""Shared test fixtures. The machine is small and shared: torch uses one thread in tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from hybrid_agent.config import Settings, get_settings
from hybrid_agent.store import Store, open_store


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    import torch

    torch.set_num_threads(1)
    yield


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """Settings with a fresh data directory (SQLite file, artifacts) under ``tmp_path``."""
    return get_settings(data_dir=tmp_path / "data", torch_threads=1)


@pytest.fixture
def store(settings: Settings) -> Iterator[Store]:
    """A migrated store over ``settings``' SQLite file."""
    s = open_store(settings)
    yield s
    s.close()
