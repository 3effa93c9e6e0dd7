"""`hybrid-agent serve` caps glibc's malloc arenas (api/server.py): under the service's mixed
load, the default of 8 arenas per core let RSS grow in steps (benchmarks/RESULTS.md, "Soak")."""

from __future__ import annotations

import ctypes
import sys

import pytest

from api.server import limit_malloc_arenas
from hybrid_agent.config import get_settings


def glibc() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        return hasattr(ctypes.CDLL("libc.so.6"), "mallopt")
    except OSError:
        return False


def test_the_default_caps_the_arenas_at_two() -> None:
    assert get_settings().malloc_arena_max == 2


@pytest.mark.skipif(not glibc(), reason="mallopt is glibc's; other allocators have no arenas")
def test_the_cap_is_set_through_mallopt() -> None:
    assert limit_malloc_arenas(2) is True


def test_zero_leaves_the_allocator_alone() -> None:
    assert limit_malloc_arenas(0) is False
