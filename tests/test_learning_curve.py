"""benchmarks.learning_curve: a resumed run goes on counting its training time."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from benchmarks import learning_curve
from benchmarks.common import TrainClock


def test_the_seconds_recorded_at_a_checkpoint_are_those_a_resume_starts_from(
    tmp_path: Path,
) -> None:
    path = tmp_path / learning_curve.CLOCK_FILE
    assert math.isnan(learning_curve.resumed_seconds(path, 200))  # nothing recorded
    learning_curve.record_seconds(path, 200, 12.5)
    assert learning_curve.resumed_seconds(path, 200) == 12.5
    # A checkpoint newer than the record (the run died before writing it): unknown, not 0.
    assert math.isnan(learning_curve.resumed_seconds(path, 400))
    path.write_text("{not json")
    assert math.isnan(learning_curve.resumed_seconds(path, 200))
    assert TrainClock(12.5).seconds >= 12.5
    assert math.isnan(TrainClock(math.nan).seconds)


def test_a_resumed_run_continues_the_clock_of_the_run_it_resumes(tmp_path: Path) -> None:
    out = tmp_path / "lc"
    common = [
        "--env-id", "ALE/Breakout-v5", "--learning-starts", "100", "--eval-every", "100",
        "--eval-episodes", "1", "--final-eval-episodes", "1", "--random-episodes", "1",
        "--max-episode-steps", "50", "--threads", "1", "--set", "checkpoint_every=100",
        "--set", "buffer_size=1000", "--out", str(out),
    ]  # fmt: skip
    assert learning_curve.main(["--steps", "200", *common]) == 0
    recorded = json.loads((out / learning_curve.CLOCK_FILE).read_text())
    assert recorded["step"] == 200 and recorded["train_wall_s"] > 0
    assert learning_curve.main(["--steps", "300", "--resume", *common]) == 0
    with (out / "learning_curve.csv").open() as f:
        rows = {int(r["step"]): float(r["train_wall_s"]) for r in csv.DictReader(f)}
    # The first process's rows, then the resumed one's, on one clock that never went back.
    assert rows[300] > recorded["train_wall_s"] >= rows[100]
