"""Files under the artifacts directory: per-step arrays (``.npz``, no pickle) and videos.

Every artifact directory is named by a row id that the store generated (hex), never by a path a
client sent, so a request cannot reach outside the artifacts root. Writes are atomic: files are
written into a hidden staging directory which is then renamed into place in one step; the row
that references it is committed afterwards, and directories without such a row are orphans that
:meth:`Artifacts.remove_orphans` deletes.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from hybrid_agent.store.rows import is_id

STAGING_PREFIX = ".staging-"
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class DiskFullError(OSError):
    """A write failed for lack of space; says which file and how much space was left."""

    def __init__(self, what: str, free: int, root: Path) -> None:
        message = f"no space left on device writing {what} ({free:,} bytes free under {root})"
        super().__init__(errno.ENOSPC, message)
        self.free = free

    def __str__(self) -> str:
        return str(self.strerror)


def free_bytes(path: Path) -> int:
    """Free bytes on the file system of ``path`` (or of its nearest existing parent)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return shutil.disk_usage(path).free


def _check_id(item_id: str) -> str:
    if not is_id(item_id):
        raise ValueError(f"not a store id: {item_id!r}")
    return item_id


def write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` (compressed, no object arrays)."""
    for name, arr in arrays.items():
        if arr.dtype == object:
            raise ValueError(f"array {name!r} has dtype object; only plain dtypes are stored")
    with path.open("wb") as f:
        np.savez_compressed(f, allow_pickle=False, **dict(arrays))


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """Read every array of ``path``; pickled objects are refused (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


class Artifacts:
    """The artifacts root, with one directory per stored item: ``<root>/<kind>/<id>/``."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def dir_for(self, kind: str, item_id: str) -> Path:
        return self.root / kind / _check_id(item_id)

    def relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def resolve(self, relative: str) -> Path:
        """The absolute path of a directory the store recorded (refuses anything outside)."""
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root.resolve()):
            raise ValueError(f"artifact path outside the artifacts root: {relative!r}")
        return path

    @contextmanager
    def staged(self, kind: str, item_id: str) -> Iterator[Path]:
        """Yield an empty staging directory; on success rename it to ``dir_for(kind, id)``.

        On error the staging directory is removed and nothing appears under the final name.
        """
        final = self.dir_for(kind, item_id)
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{item_id}-", dir=final.parent))
        try:
            yield staging
            os.replace(staging, final)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise

    @contextmanager
    def writing(self, path: Path) -> Iterator[None]:
        """Around one file's write: a full disk becomes :class:`DiskFullError` naming the
        file (relative to the root, without the staging prefix) and the space left."""
        try:
            yield
        except OSError as e:
            if e.errno not in NO_SPACE or isinstance(e, DiskFullError):
                raise
            item = path.parent.name.removeprefix(STAGING_PREFIX).split("-", 1)[0]
            what = f"{path.parent.parent.name}/{item}/{path.name}"
            raise DiskFullError(what, free_bytes(self.root), self.root) from e

    def remove(self, kind: str, item_id: str) -> None:
        shutil.rmtree(self.dir_for(kind, item_id), ignore_errors=True)

    def remove_orphans(
        self, kind: str, is_referenced: Callable[[str], bool], *, older_than_s: float = 3600.0
    ) -> list[str]:
        """Delete staging leftovers and directories no row references; return their names.

        Only entries older than ``older_than_s`` go, so a write in progress in another service
        instance sharing this directory is left alone.
        """
        base = self.root / kind
        if not base.is_dir():
            return []
        cutoff = time.time() - older_than_s
        removed = []
        for entry in base.iterdir():
            if not entry.is_dir() or entry.stat().st_mtime > cutoff:
                continue
            staging = entry.name.startswith(STAGING_PREFIX)
            if staging or not is_id(entry.name) or not is_referenced(entry.name):
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry.name)
        return removed
