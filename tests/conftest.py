"""Shared test fixtures. The machine is small and shared: torch uses one thread in tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> Iterator[None]:
    import torch

    torch.set_num_threads(1)
    yield
