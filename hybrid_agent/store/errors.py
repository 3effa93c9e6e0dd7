"""When the store is unavailable, and how its writers wait for it to come back.

An outage of the database (PostgreSQL stopped or restarting, a connection pool exhausted,
SQLite locked past its busy timeout or failing on disk I/O) is not a bug of a request: the HTTP
API answers 503 with ``Retry-After`` (``api/errors.py``), and the service's own writers retry
with bounded backoff (:func:`retrying`) so that work in flight is finished or failed, never
left ``queued`` or ``running`` by a passing outage.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy import exc as sa

log = logging.getLogger(__name__)
T = TypeVar("T")

RETRY_AFTER_S = 5  # what a 503 tells clients: about the time a restarting database takes
FIRST_WAIT_S = 0.25
MAX_WAIT_S = 5.0

# SQLite reports these as OperationalError as well; they mean the file can't be used now, not
# that the statement is wrong.
_SQLITE_UNAVAILABLE = (
    "database is locked",
    "disk i/o error",
    "unable to open database file",
    "database or disk is full",
)


class StoreUnavailable(RuntimeError):
    """The store stayed unavailable past a writer's bound; ``args[0]`` says for how long."""


def unavailable(error: BaseException) -> bool:
    """Whether ``error`` means "the database is unavailable now" rather than a bad statement."""
    if isinstance(error, StoreUnavailable | sa.TimeoutError):  # TimeoutError: pool exhausted
        return True
    if isinstance(error, sa.DBAPIError) and error.connection_invalidated:
        return True
    if isinstance(error, sa.InterfaceError):
        return True
    if isinstance(error, sa.OperationalError):
        orig = error.orig
        if orig is not None and type(orig).__module__.startswith("sqlite3"):
            return any(m in str(orig).lower() for m in _SQLITE_UNAVAILABLE)
        return True  # PostgreSQL: refused, terminated by the administrator, shutting down
    return False


def describe(error: BaseException) -> str:
    """One line naming the cause, without the statement or its parameters."""
    cause = getattr(error, "orig", None) or error
    first = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    return f"{type(cause).__name__}: {first}"[:300]


def retrying(
    write: Callable[[], T],
    *,
    what: str,
    for_s: float,
    stop: threading.Event | None = None,
) -> T:
    """``write()``, retried while the store is unavailable, for at most ``for_s`` seconds
    (waits of 0.25 s doubling to 5 s); then :class:`StoreUnavailable`. Other errors, and the
    first error once ``stop`` is set, are raised as they are."""
    start = time.monotonic()
    wait = FIRST_WAIT_S
    while True:
        try:
            return write()
        except Exception as e:
            if not unavailable(e) or (stop is not None and stop.is_set()):
                raise
            waited = time.monotonic() - start
            if waited >= for_s:
                raise StoreUnavailable(
                    f"{what}: the store was unavailable for {waited:.0f} s ({describe(e)})"
                ) from e
            log.warning("%s: store unavailable (%s); retrying in %.2f s", what, describe(e), wait)
            if stop is not None:
                if stop.wait(wait):
                    raise
            else:
                time.sleep(wait)
            wait = min(wait * 2, MAX_WAIT_S)
