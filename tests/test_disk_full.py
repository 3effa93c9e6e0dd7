"""The disk fills: /readyz says so before writes fail, an episode whose write fails says which
file and how much space was left, finished episodes stay readable, and new episodes succeed
once space is freed. The real case mounts a small tmpfs (as root, as CI runs); the fake writer
case runs everywhere."""

from __future__ import annotations

import errno
import os
import sqlite3
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from server_fixture import run_server, server_settings_for, wait_episode

from hybrid_agent.store.artifacts import Artifacts, DiskFullError, free_bytes

MB = 1024 * 1024


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (make test as root, as CI runs it)")
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"mount -t tmpfs failed here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path, leave: int) -> Path:
    """A file that leaves ``leave`` bytes free on ``disk``."""
    filler = disk / "filler"
    filler.unlink(missing_ok=True)
    size = free_bytes(disk) - leave
    with filler.open("wb") as f:
        chunk = b"\0" * MB
        while size > 0:
            f.write(chunk[: min(MB, size)])
            size -= MB
    return filler


def test_a_full_disk_is_reported_and_survived(small_disk: Path) -> None:
    settings = server_settings_for(small_disk, min_free_bytes=6 * MB, store_retry_s=2)
    video = {"env_id": "ALE/VideoPinball-v5", "seed": 1, "max_steps": 1000, "record_video": True}
    with run_server(settings) as live:
        c = live.client
        assert c.get("/readyz").status_code == 200
        first = c.post("/v1/episodes", json=video).json()
        first = wait_episode(c, first["id"])
        assert first["status"] == "succeeded", first

        filler = fill(small_disk, leave=4 * MB)  # under min_free_bytes: not ready any more
        ready = c.get("/readyz")
        assert ready.status_code == 503 and ready.json()["type"].endswith("low-disk")
        assert "bytes free" in ready.json()["detail"]

        gif = len(c.get(f"/v1/episodes/{first['id']}/video").content)
        room = 128 * 1024  # for the rows of an episode (SQLite pages and WAL), not for a video
        assert gif > 2 * room, gif
        fill(small_disk, leave=room)
        r = c.post("/v1/episodes", json={**video, "seed": 2})
        assert r.status_code == 202, r.text
        full = wait_episode(c, r.json()["id"], timeout_s=300)
        assert full["status"] == "failed", full
        assert "no space left on device writing episodes/" in full["error"], full["error"]
        assert "bytes free under" in full["error"]

        # what finished before is intact
        again = c.get(f"/v1/episodes/{first['id']}")
        assert again.status_code == 200 and again.json()["status"] == "succeeded"
        assert c.get(f"/v1/episodes/{first['id']}/steps").status_code == 200
        assert c.get(f"/v1/episodes/{first['id']}/video").status_code == 200

        filler.unlink()
        assert c.get("/readyz").status_code == 200
        r = c.post("/v1/episodes", json={**video, "seed": 3})
        assert wait_episode(c, r.json()["id"])["status"] == "succeeded"
    database = small_disk / "data" / "hybrid_agent.db"
    if database.exists():  # the SQLite run (PostgreSQL keeps its files elsewhere)
        with sqlite3.connect(database) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)


def test_a_write_that_finds_no_space_names_the_file_and_the_space_left(tmp_path: Path) -> None:
    artifacts = Artifacts(tmp_path / "artifacts")
    with (
        pytest.raises(DiskFullError) as info,
        artifacts.staged("episodes", "ab" * 16) as staging,
        artifacts.writing(staging / "video.gif"),
    ):
        raise OSError(errno.ENOSPC, "No space left on device")
    message = str(info.value)
    assert message.startswith(f"no space left on device writing episodes/{'ab' * 16}/video.gif (")
    assert "bytes free under" in message and info.value.errno == errno.ENOSPC
    assert not (tmp_path / "artifacts" / "episodes" / ("ab" * 16)).exists()  # nothing half-written


def test_other_write_errors_pass_through(tmp_path: Path) -> None:
    artifacts = Artifacts(tmp_path)
    with pytest.raises(PermissionError), artifacts.writing(tmp_path / "x"):
        raise PermissionError(errno.EACCES, "Permission denied")


def test_readyz_says_low_disk_before_writes_fail(tmp_path: Path) -> None:
    # a threshold above what any disk has: the fake of a nearly full one, without root
    with run_server(server_settings_for(tmp_path, min_free_bytes=2**62)) as live:
        r = live.client.get("/readyz")
    assert r.status_code == 503 and r.json()["type"].endswith("low-disk")
