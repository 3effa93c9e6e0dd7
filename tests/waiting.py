"""Polling for a state another thread or process reaches: the tests' one way to wait.

A deadline only bounds how long a test may hang; no test asserts how fast a state is reached.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
POLL_S = 0.02


def wait_for(
    fetch: Callable[[], T],
    until: Callable[[T], bool],
    what: str = "condition",
    timeout_s: float = 120.0,
) -> T:
    """``fetch()`` again and again until ``until`` holds for its value; return that value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = fetch()
        if until(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s; last: {value!r}")
        time.sleep(POLL_S)


def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = 60.0) -> None:
    """Wait until ``condition()`` is true."""
    wait_for(condition, bool, what, timeout_s)
