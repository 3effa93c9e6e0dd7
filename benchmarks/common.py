"""Plumbing shared by the benchmarks: threads, machine facts, peak RSS, tables, the JSON line.

Every benchmark prints progress to stderr, a readable table to stdout and, as the last line of
stdout, one JSON object (:func:`emit_json`), so a driver can parse ``stdout.splitlines()[-1]``.
Sides whose memory must be measured separately run in child processes (:func:`run_child`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from hybrid_agent.config import Settings
    from hybrid_agent.executor import DQNConfig
    from hybrid_agent.store import Store
    from hybrid_agent.training.spec import JobSpec

REPO_ROOT = Path(__file__).resolve().parent.parent


def positive_int(text: str) -> int:
    """argparse type for counts that must be >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_threads_argument(parser: argparse.ArgumentParser, default: int) -> None:
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=default,
        help=f"torch intra-op threads, the same for every side (default {default})",
    )


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        metavar="KEY=VALUE",
        action="append",
        default=[],
        help="override a field of our DQN config, e.g. --set bf16=false (repeatable)",
    )


def our_config(preset: str, assignments: Sequence[str], **fixed: Any) -> DQNConfig:
    """``preset`` with the benchmark's own overrides, then the ``--set`` ones (flat or grouped
    keys), validated."""
    from hybrid_agent.executor import ConfigError, get_preset, load_config, parse_assignments

    try:
        own = load_config(get_preset(preset), **fixed)
        return load_config(own, **parse_assignments(list(assignments)))
    except ConfigError as error:
        sys.exit(f"--set: {error}")


def set_threads(n: int) -> None:
    """Pin torch's intra-op thread count so both sides of a comparison use the same."""
    import torch

    torch.set_num_threads(n)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def sb3_version() -> str | None:
    try:
        import stable_baselines3
    except ImportError:
        return None
    return str(stable_baselines3.__version__)


def machine_info(threads: int | None = None) -> dict[str, Any]:
    """The facts RESULTS.md asks for with every number: when, on what, with how many threads."""
    import torch

    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "torch_threads": threads,
        "torch": torch.__version__,
        "sb3": sb3_version(),
        "python": platform.python_version(),
    }


def warn_if_busy() -> None:
    """Timings from a machine that other work keeps busy are noise; say so up front."""
    load, cpus = os.getloadavg()[0], os.cpu_count() or 1
    if load > 0.5 * cpus:
        log(f"warning: load average {load:.1f} on {cpus} CPUs; timings will be noisy")


def require_sb3() -> ModuleType:
    """Import stable_baselines3 or exit with the command that installs it."""
    try:
        import stable_baselines3
    except ImportError:
        sys.exit(
            "stable-baselines3 is needed for this benchmark: pip install 'hybrid-agent[bench]'"
        )
    return stable_baselines3


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def describe(values: Sequence[float]) -> dict[str, float]:
    """Mean, median, spread and tail of a sample (floats, ready for JSON)."""
    a = np.asarray(values, dtype=np.float64)
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "std": float(a.std()),
        "min": float(a.min()),
        "max": float(a.max()),
        "p99": float(np.percentile(a, 99)),
    }


def play_episodes(
    policy: Callable[[Any], int], env: Any, episodes: int, seed: int
) -> tuple[list[float], list[int]]:
    """Raw game returns and lengths of ``episodes`` full episodes; episode ``i`` is reset with
    ``seed + i``, so every policy measured this way meets the same start states.

    The return sums ``info["raw_reward"]`` (the game's own reward, before any shaping) where the
    env reports it.
    """
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += float(info.get("raw_reward", reward))
            steps += 1
            done = terminated or truncated
        returns.append(total)
        lengths.append(steps)
    return returns, lengths


class TrainClock:
    """Wall time of training alone: time spent inside :meth:`paused` (evaluations) is left out,
    since a better policy plays longer evaluation episodes and should not be charged for it."""

    def __init__(self, start_seconds: float = 0.0) -> None:
        # start_seconds: training time already spent before this process (a resumed run); NaN
        # when unknown, so the seconds are reported as unknown rather than restarting at 0
        self.start_seconds = start_seconds
        self.restart()

    def restart(self) -> None:
        self._started = time.perf_counter()
        self.paused_seconds = 0.0

    @property
    def seconds(self) -> float:
        return self.start_seconds + time.perf_counter() - self._started - self.paused_seconds

    @contextmanager
    def paused(self) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.paused_seconds += time.perf_counter() - t0


def fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}"
    if isinstance(value, float):
        decimals = 3 if abs(value) < 10 else 1 if abs(value) < 1000 else 0
        return f"{value:,.{decimals}f}"
    return str(value)


def print_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """Print ``rows`` under ``headers``; the first column (a label) left-aligned, the rest right."""
    cells = [[fmt(v) for v in row] for row in rows]
    widths = [max([len(h), *(len(r[i]) for r in cells)]) for i, h in enumerate(headers)]

    def line(values: Sequence[str]) -> str:
        pairs = enumerate(zip(values, widths, strict=True))
        return "  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in pairs)

    print(f"\n{title}", line(headers), line(["-" * w for w in widths]), *map(line, cells), sep="\n")
    print(flush=True)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def emit_json(result: dict[str, Any]) -> None:
    """The benchmark's machine-readable answer; must be the last thing written to stdout."""
    print(json.dumps(result), flush=True)


def last_json_line(stdout: str) -> dict[str, Any]:
    lines = [line for line in stdout.splitlines() if line.strip()]
    if not lines:
        raise RuntimeError("child printed nothing on stdout")
    parsed = json.loads(lines[-1])
    if not isinstance(parsed, dict):
        raise RuntimeError(f"child's last line is not a JSON object: {lines[-1][:200]}")
    return parsed


def run_child(module: str, args: Sequence[str]) -> dict[str, Any]:
    """Run ``python -m module args`` in a fresh process and return its last-line JSON.

    A fresh process per side keeps peak RSS separable and stops one side's allocations or
    thread pools from colouring the other's timings. The child's stderr (progress) passes through.
    """
    cmd = [sys.executable, "-m", module, *args]
    log(f"$ {' '.join(cmd)}")
    proc = subprocess.run(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
    return last_json_line(proc.stdout)


def run_job_here(store: Store, settings: Settings, spec: JobSpec) -> tuple[str, Path, float]:
    """Run ``spec`` as a real job (store, worker, checkpoints) in this process, to the end.

    Returns (job id, the registered model's directory, seconds); raises RuntimeError when the
    job does not complete with a model.
    """
    from hybrid_agent.store import ModelRegistry
    from hybrid_agent.store.jobs import JobRepository
    from hybrid_agent.training.worker import run_job

    repo = JobRepository(store)
    job_id = repo.create(kind=spec.kind, spec=spec.model_dump(mode="json")).id
    attempt = repo.claim(job_id)
    assert attempt is not None
    start = time.perf_counter()
    outcome = run_job(store, settings, job_id, attempt)
    seconds = time.perf_counter() - start
    job = repo.get(job_id)
    model = ModelRegistry(store).get(job.model_name) if job and job.model_name else None
    if outcome != "completed" or model is None:
        raise RuntimeError(f"job {job_id} ended {outcome}: {job.error if job else 'vanished'}")
    return job_id, Path(model.path), seconds
