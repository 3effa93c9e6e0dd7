"""The soak benchmark's bookkeeping: route names, error classes, growth slopes, /proc reads."""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

import httpx
import pytest

from benchmarks.soak import Recorder, error_rows, sample, trend


def test_ids_are_normalised_and_statuses_classified() -> None:
    answers = {"/a": 200, "/b": 429, "/c": 503, "/d": 500}

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.startswith("/v1/episodes/"):
            return httpx.Response(404, text="gone")
        return httpx.Response(answers.get(request.url.path, 200))

    rec = Recorder()
    with httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x") as http:
        episode = "0123456789abcdef0123456789abcdef"
        rec.call(http, "GET", f"/v1/episodes/{episode}/steps?start=0")
        for path in answers:
            rec.call(http, "GET", path)
    assert "GET /v1/episodes/{id}/steps" in rec.latency_ms
    classes = {(e["route"], e["status"]): e["class"] for e in error_rows(rec)}
    assert classes == {
        ("GET /v1/episodes/{id}/steps", "404"): "error",
        ("GET /b", "429"): "deliberate",
        ("GET /c", "503"): "deliberate",
        ("GET /d", "500"): "error",
    }


def test_slope_per_hour_skips_the_warm_up() -> None:
    # A jump during the first 20% (warm-up), then 1 MiB a minute: 60 MiB an hour.
    samples = [
        {"t_s": t, "rss_mib": (500.0 if t >= 10 else 100.0) + t / 60, "open_files": 10}
        | {"threads": 5, "db_fds": 3, "db_main_fds": 1}
        for t in range(0, 101, 5)
    ]
    growth = trend(samples, duration=100.0)
    assert growth["rss_mib"]["slope_per_hour"] == pytest.approx(60.0)
    assert growth["open_files"]["slope_per_hour"] == pytest.approx(0.0, abs=1e-9)
    assert growth["rss_mib"]["first"] == 100.0


def test_sample_counts_the_fds_on_the_database(tmp_path: Path) -> None:
    db = tmp_path / "x.db"
    connection = sqlite3.connect(db)
    try:
        connection.execute("PRAGMA journal_mode=WAL")
        connection.execute("CREATE TABLE t (x)")
        s = sample(os.getpid(), db=db, t=1.0)
    finally:
        connection.close()
    assert s["rss_mib"] > 0 and s["open_files"] > 0 and s["threads"] >= 1
    assert s["db_main_fds"] == 1 and s["db_fds"] >= 2  # the file and its -wal (and -shm)
