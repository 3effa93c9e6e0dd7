"""Training metrics: one JSON line per record in `metrics.jsonl`, plus TensorBoard when present.

Scalar names follow SB3/CleanRL (`rollout/ep_rew_mean`, `train/loss`, `eval/mean_reward`,
`time/fps` ...). `rollout/ep_rew_mean` is always the game's raw return; the shaped return is
`rollout/ep_shaped_rew_mean` (ARCHITECTURE.md rule 5).

Lives in `executor` (not `training`) because `DQN.learn` writes it and docs/ARCHITECTURE.md
keeps `executor` free of imports from `training`.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

METRICS_FILE = "metrics.jsonl"


class MetricsLogger:
    """Append `{"step": n, name: value, ...}` records; mirror them to TensorBoard if installed."""

    def __init__(self, run_dir: Path, *, tensorboard: bool = True) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.path = run_dir / METRICS_FILE
        self._file = self.path.open("a", encoding="utf-8")
        self._writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # the [tensorboard] extra is optional
                pass
            else:
                self._writer = SummaryWriter(log_dir=str(run_dir / "tensorboard"))

    def log(self, step: int, scalars: Mapping[str, float | None]) -> None:
        values = {k: float(v) for k, v in scalars.items() if v is not None and math.isfinite(v)}
        self._file.write(json.dumps({"step": int(step), **values}) + "\n")
        self._file.flush()
        if self._writer is not None:
            for name, value in values.items():
                self._writer.add_scalar(name, value, int(step))

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_metrics(path: Path) -> Iterator[dict[str, float]]:
    """The records of a `metrics.jsonl` file (a run dir or the file itself), in order."""
    file = path / METRICS_FILE if path.is_dir() else path
    with file.open(encoding="utf-8") as lines:
        for line in lines:
            if line.strip():
                yield json.loads(line)


class ProgressLine:
    """`step/total | sps | recent return | eps` on one stderr line, redrawn twice a second."""

    def __init__(self, total: int) -> None:
        self.total = total
        self._next_draw = 0.0

    def show(self, step: int, sps: float, recent_return: float | None, epsilon: float) -> None:
        now = time.monotonic()
        if now < self._next_draw and step < self.total:
            return
        self._next_draw = now + 0.5
        shown = "-" if recent_return is None else f"{recent_return:.1f}"
        sys.stderr.write(
            f"\r{step:>{len(str(self.total))}}/{self.total} steps | {sps:7.1f} sps | "
            f"return {shown:>9} | eps {epsilon:.3f} "
        )
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")
        sys.stderr.flush()
