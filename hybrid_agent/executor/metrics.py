"""Training metrics: one JSON line per record in `metrics.jsonl`, plus TensorBoard when present.

The run's hyperparameters go to `hparams.json` beside it (not into `metrics.jsonl`, whose every
line is a `{"step": n, ...}` record) and to TensorBoard's HParams tab: see `MetricsLogger.hparams`.

Scalar names follow SB3/CleanRL (`rollout/ep_rew_mean`, `train/loss`, `eval/mean_reward`,
`time/fps` ...). `rollout/ep_rew_mean` is always the game's raw return; the shaped return is
`rollout/ep_shaped_rew_mean` (ARCHITECTURE.md rule 5).

Lives in `executor` (not `training`) because `DQN.learn` writes it and docs/ARCHITECTURE.md
keeps `executor` free of imports from `training`.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

METRICS_FILE = "metrics.jsonl"
HPARAMS_FILE = "hparams.json"

HParam = int | float | str | bool


def flatten_hparams(config: Mapping[str, Any], prefix: str = "") -> dict[str, HParam]:
    """``config`` as one level of scalars: nested groups joined with dots (``replay.buffer_size``),
    lists, tuples and None as strings (JSON for the sequences), so TensorBoard takes every value."""
    flat: dict[str, HParam] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_hparams(value, prefix=f"{name}."))
        elif isinstance(value, bool | int | float | str):
            flat[name] = value
        elif isinstance(value, list | tuple):
            flat[name] = json.dumps(list(value), default=str)
        else:  # None, enums, paths ...
            flat[name] = str(value)
    return flat


class MetricsLogger:
    """Append `{"step": n, name: value, ...}` records; mirror them to TensorBoard if installed."""

    def __init__(self, run_dir: Path, *, tensorboard: bool = True) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir = run_dir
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

    def hparams(self, config: Mapping[str, Any], metrics: Mapping[str, float | None]) -> None:
        """The run's hyperparameters (``config``, flattened by :func:`flatten_hparams`) and the
        ``metrics`` they scored (non-finite and None ones dropped): written to ``hparams.json``
        (``{"hparams": {...}, "metrics": {...}}``, replaced atomically, so a later call, say
        at the end of a resumed run, leaves the latest) and, when TensorBoard is installed, to
        its HParams tab with ``SummaryWriter.add_hparams`` in this run's TensorBoard dir."""
        flat = flatten_hparams(config)
        values = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(v)}
        target = self.run_dir / HPARAMS_FILE
        tmp = target.with_name(f".{HPARAMS_FILE}.{os.getpid()}.tmp")
        tmp.write_text(
            json.dumps({"hparams": flat, "metrics": values}, indent=2) + "\n", encoding="utf-8"
        )
        os.replace(tmp, target)
        if self._writer is not None:
            # run_name ".": the same run dir as the scalars, so the HParams tab links to them
            self._writer.add_hparams(flat, values, run_name=".")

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
    """A tqdm bar on stderr: ``step/total`` steps, elapsed and remaining time, and as postfix
    the steps per second, the recent mean return and epsilon. tqdm's ``disable=None``: no bar
    at all (nothing written) when the stream is not a TTY (a log file, a pipe, CI)."""

    POSTFIX_EVERY_S = 0.5  # the postfix is formatted at most this often

    def __init__(self, total: int, *, initial: int = 0, file: IO[str] | None = None) -> None:
        from tqdm import tqdm

        self.total = total
        self._next_postfix = 0.0
        self._bar = tqdm(
            total=total,
            initial=initial,
            file=file if file is not None else sys.stderr,
            disable=None,
            unit="step",
            dynamic_ncols=True,
            mininterval=0.5,
            bar_format="{percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} steps "
            "[{elapsed}<{remaining}{postfix}]",
        )

    @property
    def disabled(self) -> bool:
        return bool(self._bar.disable)

    def show(self, step: int, sps: float, recent_return: float | None, epsilon: float) -> None:
        bar = self._bar
        if bar.disable:
            return
        now = time.monotonic()
        if now >= self._next_postfix or step >= self.total:
            self._next_postfix = now + self.POSTFIX_EVERY_S
            shown = "-" if recent_return is None else f"{recent_return:.1f}"
            bar.set_postfix_str(f"{sps:.1f} sps, return {shown}, eps {epsilon:.3f}", refresh=False)
        if step > bar.n:
            bar.update(step - bar.n)

    def close(self) -> None:
        self._bar.close()
