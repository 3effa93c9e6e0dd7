"""Soak: minutes of mixed traffic against one service process, watching it for growth and errors.

    python -m benchmarks.soak [--duration-s 600] [--sample-s 10] [--churn-s S] [--out FILE]

Starts ``hybrid-agent serve`` in its own process (fresh data directory, SQLite, uvicorn at log
level warning, torch on one thread, a free loopback port; its stderr goes to a log file whose
warnings and tracebacks are counted) and drives it from threads of this process with httpx for
``--duration-s``:

- 2 session clients at full speed: a server-side CartPole session (``client_env`` false) stepped
  in a closed loop, reset when an episode ends, closed and reopened every ``--churn-s`` (default
  120 s, or a quarter of the run when that is shorter) so session churn is exercised;
- 1 episode submitter: a CartPole episode (200 steps at most) every ~2 s, every 10th one a Video
  Pinball episode (300 steps); a 429 is back-pressure: counted, then it waits Retry-After;
- 1 reader: the episode list, a recent episode, its steps and planner calls, the models,
  ``/metrics`` and ``/readyz``, with 0.05 s between rounds;
- an analysis of a few finished CartPole episodes every ~60 s (the first after 20 s);
- one short CartPole training job at the start, polled until it ends.

Every ``--sample-s`` it reads the service process from /proc: RSS, open files, threads, and the
file descriptors on the SQLite database, its -wal and -shm (what SQLite connections hold open;
``db main`` counts those on the database file alone, one per connection), and the RSS of its
child processes (job workers). At the end it sends SIGTERM, kills after a grace period, and
reports whether the service exited cleanly and whether any child outlived it.

Reports the samples; for RSS, open files, threads and DB fds the least-squares slope per hour
over the samples after a warm-up (the first 60 s or first 20% of the run, whichever is shorter)
with first/last/max; per route (ids normalised to ``{id}``) count, p50, p99 and max latency in
ms; every non-2xx answer by route and status, 429 and 503 counted as deliberate, anything else
(and any connection error or timeout) as an error; the job's final status, episodes by status,
and the load average at start and end. The last stdout line is the JSON summary (``--out`` also
writes it to a file). The exit code is 0 either way; non-deliberate errors are listed at the end.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import sqlite3
import subprocess
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks.common import describe, emit_json, log, machine_info, print_table
from benchmarks.service_latency import free_port, start_server

CARTPOLE, PINBALL = "CartPole-v1", "ALE/VideoPinball-v5"
DELIBERATE = {429, 503}  # back-pressure (queue full) and not-ready: the service saying "later"
ID = re.compile(r"/[0-9a-f]{32}(?=/|$)")
JOB_SPEC = {"env_id": CARTPOLE, "total_steps": 3000, "seed": 0, "eval": {"every_steps": 1000}}
TERMINAL = {"succeeded", "failed", "cancelled"}
GRACE_S = 30.0
METRICS = ("rss_mib", "open_files", "threads", "db_fds", "db_main_fds")


class Recorder:
    """Latency per route and every answer's status; thread-safe."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency_ms: dict[str, list[float]] = defaultdict(list)
        self.statuses: Counter[tuple[str, str]] = Counter()
        self.examples: dict[tuple[str, str], str] = {}  # first body of each non-2xx kind

    def call(
        self, client: httpx.Client, method: str, path: str, **kw: Any
    ) -> httpx.Response | None:
        route = f"{method} {ID.sub('/{id}', path.split('?', 1)[0])}"
        start = time.perf_counter()
        try:
            response = client.request(method, path, **kw)
        except httpx.HTTPError as e:
            self._add(route, time.perf_counter() - start, type(e).__name__, repr(e))
            return None
        ms = time.perf_counter() - start
        status = str(response.status_code)
        self._add(route, ms, status, "" if response.is_success else response.text[:300])
        return response

    def _add(self, route: str, seconds: float, status: str, body: str) -> None:
        with self.lock:
            self.latency_ms[route].append(seconds * 1000)
            self.statuses[(route, status)] += 1
            if body and (route, status) not in self.examples:
                self.examples[(route, status)] = body


def ok(r: httpx.Response | None) -> bool:
    return r is not None and r.is_success


def retry_after(r: httpx.Response | None, default: float = 1.0) -> float:
    try:
        return float(r.headers.get("Retry-After", default)) if r is not None else default
    except ValueError:
        return default


# --------------------------------------------------------------------------- traffic


class Traffic:
    def __init__(self, base_url: str, stop: threading.Event, churn_s: float) -> None:
        self.base_url, self.stop, self.churn_s = base_url, stop, churn_s
        self.rec = Recorder()
        self.lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self.job: dict[str, Any] = {"spec": JOB_SPEC, "final_status": None}
        self.crashes: list[str] = []  # a traffic thread that died: the numbers are incomplete

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=30.0)

    def count(self, key: str) -> None:
        with self.lock:
            self.counts[key] += 1

    def session_client(self, i: int) -> None:
        with self.client() as http:
            while not self.stop.is_set():
                body = {"env_id": CARTPOLE, "client_env": False, "seed": i}
                r = self.rec.call(http, "POST", "/v1/sessions", json=body)
                if not ok(r):
                    self.stop.wait(retry_after(r))
                    continue
                assert r is not None
                sid, opened = r.json()["id"], time.monotonic()
                self.count("sessions_opened")
                while not self.stop.is_set() and time.monotonic() - opened < self.churn_s:
                    r = self.rec.call(http, "POST", f"/v1/sessions/{sid}/step", json={})
                    if r is not None and r.status_code == 404:
                        break  # gone (idle timeout?): open another
                    if not ok(r):
                        self.stop.wait(0.1)
                        continue
                    assert r is not None
                    self.count("steps")
                    answer = r.json()
                    if answer["terminated"] or answer["truncated"]:
                        self.rec.call(http, "POST", f"/v1/sessions/{sid}/reset", json={})
                        self.count("session_resets")
                i += 2  # the next session of this client gets a fresh seed
                if ok(self.rec.call(http, "DELETE", f"/v1/sessions/{sid}")):
                    self.count("sessions_closed")

    def submitter(self) -> None:
        with self.client() as http:
            k = 0
            while not self.stop.is_set():
                env, steps = (PINBALL, 300) if k % 10 == 9 else (CARTPOLE, 200)
                body = {"env_id": env, "seed": k, "max_steps": steps}
                r = self.rec.call(http, "POST", "/v1/episodes", json=body)
                k += 1
                if r is not None and r.status_code == 429:
                    self.count("episodes_429")
                    self.stop.wait(retry_after(r, 5.0))
                    continue
                if ok(r):
                    self.count(f"episodes_accepted_{'pinball' if env == PINBALL else 'cartpole'}")
                self.stop.wait(2.0)

    def reader(self) -> None:
        with self.client() as http:
            while not self.stop.is_set():
                r = self.rec.call(http, "GET", "/v1/episodes?limit=20")
                items = r.json()["items"] if ok(r) and r is not None else []
                if items:
                    self.rec.call(http, "GET", f"/v1/episodes/{items[0]['id']}")
                done = [e["id"] for e in items if e["status"] == "succeeded"]
                if done:
                    self.rec.call(http, "GET", f"/v1/episodes/{done[0]}/steps")
                    self.rec.call(http, "GET", f"/v1/episodes/{done[0]}/planner-calls")
                for path in ("/v1/models", "/metrics", "/readyz"):
                    self.rec.call(http, "GET", path)
                self.count("reader_rounds")
                self.stop.wait(0.05)

    def analyst(self) -> None:
        with self.client() as http:
            wait = 20.0
            while not self.stop.wait(wait):
                wait = 60.0
                query = f"/v1/episodes?env_id={CARTPOLE}&status=succeeded&limit=5"
                r = self.rec.call(http, "GET", query)
                ids = [e["id"] for e in r.json()["items"]] if ok(r) and r is not None else []
                if ids:
                    r = self.rec.call(http, "POST", "/v1/analyses", json={"episode_ids": ids})
                    self.count("analyses_ok" if ok(r) else "analyses_failed")

    def trainer(self) -> None:
        with self.client() as http:
            start = time.monotonic()
            r = self.rec.call(http, "POST", "/v1/jobs", json=JOB_SPEC)
            if not ok(r):
                self.job["final_status"] = f"not accepted: {r.status_code if r else 'no answer'}"
                return
            assert r is not None
            job_id = r.json()["id"]
            self.job["id"] = job_id
            while not self.stop.wait(2.0):
                r = self.rec.call(http, "GET", f"/v1/jobs/{job_id}")
                if ok(r) and r is not None:
                    job = r.json()
                    self.job.update(status=job["status"], step=job["progress"].get("step"))
                    if job["status"] in TERMINAL:
                        self.job.update(
                            final_status=job["status"],
                            error=job["error"],
                            seconds=round(time.monotonic() - start, 1),
                        )
                        return

    def run_thread(self, name: str, target: Callable[[], None]) -> threading.Thread:
        def guarded() -> None:
            try:
                target()
            except Exception as e:  # reported; the run goes on without this thread
                self.crashes.append(f"{name}: {e!r}")
                log(f"traffic thread {name} died: {e!r}")

        thread = threading.Thread(target=guarded, name=name, daemon=True)
        thread.start()
        return thread


# --------------------------------------------------------------------------- /proc


def proc_status(pid: int) -> dict[str, str]:
    lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    return {k: v.strip() for k, _, v in (line.partition(":") for line in lines)}


def descendants(pid: int) -> list[int]:
    parents: dict[int, list[int]] = defaultdict(list)
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            parents[ppid].append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        children = parents.get(todo.pop(), [])
        out += children
        todo += children
    return out


def rss_mib(pid: int) -> float:
    try:
        return int(proc_status(pid).get("VmRSS", "0 kB").split()[0]) / 1024
    except (OSError, ValueError):
        return 0.0  # exited between the listing and the read


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def sample(pid: int, db: Path, t: float) -> dict[str, Any]:
    status = proc_status(pid)
    targets = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        with contextlib.suppress(OSError):  # closed meanwhile
            targets.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
    db_files = {str(db), f"{db}-wal", f"{db}-shm", f"{db}-journal"}
    children = descendants(pid)
    return {
        "t_s": round(t, 1),
        "rss_mib": int(status["VmRSS"].split()[0]) / 1024,
        "open_files": len(targets),
        "threads": int(status["Threads"]),
        "db_fds": sum(target in db_files for target in targets),
        "db_main_fds": sum(target == str(db) for target in targets),
        "children": len(children),
        "children_rss_mib": sum(rss_mib(c) for c in children),
        "cpu_s": cpu_seconds(pid),
        "load_1m": round(os.getloadavg()[0], 2),
    }


def sampler(
    pid: int, db: Path, t0: float, every: float, stop: threading.Event, out: list[dict[str, Any]]
) -> None:
    while True:
        try:
            out.append(sample(pid, db, time.monotonic() - t0))
        except (OSError, KeyError, ValueError) as e:
            log(f"sample failed: {e!r}")
        if stop.wait(every):
            return


def warmup_s(duration: float) -> float:
    return round(min(60.0, 0.2 * duration), 1)


def trend(samples: list[dict[str, Any]], duration: float) -> dict[str, dict[str, Any]]:
    """First/last/max of each resource, and its least-squares slope per hour after warm-up."""
    late = [s for s in samples if s["t_s"] >= warmup_s(duration)]
    out = {}
    for key in METRICS:
        values = [float(s[key]) for s in samples]
        slope = None
        if len(late) >= 3:
            t = np.array([s["t_s"] for s in late]) / 3600
            fit = np.polyfit(t, [float(s[key]) for s in late], 1)[0]
            slope = round(float(fit), 3) + 0.0  # + 0.0: no -0.0 from rounding noise
        out[key] = {
            "first": values[0],
            "last": values[-1],
            "max": max(values),
            "slope_per_hour": slope,
        }
    return out


# --------------------------------------------------------------------------- service


def start_service(data_dir: Path, port: int, log_file: Path) -> subprocess.Popen[bytes]:
    """The service, its log (stderr) in ``log_file``."""
    with log_file.open("wb") as stderr:
        try:
            return start_server(data_dir, port, stderr=stderr)
        except RuntimeError as e:
            raise RuntimeError(f"{e}: see {log_file}") from None


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:200]
    except OSError:
        return "?"


def stop_service(proc: subprocess.Popen[bytes]) -> dict[str, Any]:
    """SIGTERM, SIGKILL after ``GRACE_S``; then give its children ``GRACE_S`` more to go.

    uvicorn shuts down gracefully on SIGTERM and then re-raises the signal, so a clean exit
    shows as -15 (or 0)."""
    children = {c: cmdline(c) for c in descendants(proc.pid)}
    start = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(timeout=GRACE_S)
        killed = False
    except subprocess.TimeoutExpired:
        proc.kill()
        code, killed = proc.wait(), True
    exited = time.monotonic() - start
    deadline = time.monotonic() + GRACE_S
    left = dict(children)
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = {c: cmd for c, cmd in left.items() if Path(f"/proc/{c}").exists()}
    return {
        "returncode": code,
        "killed_after_grace": killed,
        "seconds_to_exit": round(exited, 2),
        "children_at_stop": list(children.values()),
        "children_gone_after_s": round(time.monotonic() - start, 2),
        "children_left_running": [f"{c}: {cmd}" for c, cmd in left.items()],
        "clean": code in (0, -signal.SIGTERM) and not killed and not left,
    }


def episode_totals(base_url: str) -> dict[str, int]:
    totals = {}
    with httpx.Client(base_url=base_url, timeout=30) as http:
        for status in ("queued", "running", "succeeded", "failed", "cancelled"):
            r = http.get("/v1/episodes", params={"status": status, "limit": 1})
            totals[status] = int(r.json()["total"]) if r.is_success else -1
    return totals


def stored_statuses(db: Path) -> dict[str, dict[str, int]]:
    """Episodes and jobs by status, read from the database once the service has stopped (a clean
    shutdown leaves no episode queued or running)."""
    out: dict[str, dict[str, int]] = {}
    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as connection:
        for table in ("episodes", "jobs"):
            query = f"SELECT status, count(*) FROM {table} GROUP BY status"
            out[table] = dict(connection.execute(query).fetchall())
    return out


def service_log(path: Path) -> dict[str, Any]:
    lines = path.read_text(errors="replace").splitlines()
    return {
        "lines": len(lines),
        "tracebacks": sum("Traceback" in line for line in lines),
        "warnings_or_errors": sum(
            line.startswith(("WARNING", "ERROR", "CRITICAL")) for line in lines
        ),
        "tail": lines[-15:],
    }


# --------------------------------------------------------------------------- report


def route_stats(rec: Recorder, seconds: float) -> list[dict[str, Any]]:
    rows = []
    for route, values in sorted(rec.latency_ms.items()):
        stats = describe(values)
        rows.append(
            {
                "route": route,
                "count": len(values),
                "per_s": len(values) / seconds,
                "p50_ms": stats["median"],
                "p99_ms": stats["p99"],
                "max_ms": stats["max"],
            }
        )
    return rows


def error_rows(rec: Recorder) -> list[dict[str, Any]]:
    rows = []
    for (route, status), n in sorted(rec.statuses.items()):
        if status.isdigit() and 200 <= int(status) < 300:
            continue
        deliberate = status.isdigit() and int(status) in DELIBERATE
        rows.append(
            {
                "route": route,
                "status": status,
                "count": n,
                "class": "deliberate" if deliberate else "error",
                "example": rec.examples.get((route, status), "")[:200],
            }
        )
    return rows


def report(result: dict[str, Any]) -> None:
    samples = result["samples"]
    print_table(
        f"service process, every {result['sample_s']:g} s",
        [
            "t s",
            "RSS MiB",
            "files",
            "threads",
            "db fds",
            "db main",
            "children",
            "child MiB",
            "load",
        ],
        [
            [s[k] for k in ("t_s", *METRICS, "children", "children_rss_mib", "load_1m")]
            for s in samples
        ],
    )
    print_table(
        f"growth: slope over the samples after {result['warmup_s']:g} s of warm-up",
        ["resource", "first", "last", "max", "slope / hour"],
        [
            [k, g["first"], g["last"], g["max"], g["slope_per_hour"]]
            for k, g in result["growth"].items()
        ],
    )
    print_table(
        "latency per route",
        ["route", "count", "per s", "p50 ms", "p99 ms", "max ms"],
        [
            [r["route"], r["count"], r["per_s"], r["p50_ms"], r["p99_ms"], r["max_ms"]]
            for r in result["routes"]
        ],
    )
    if result["non_2xx"]:
        print_table(
            "non-2xx answers and failed requests",
            ["route", "status", "count", "class"],
            [[e["route"], e["status"], e["count"], e["class"]] for e in result["non_2xx"]],
        )
    print(f"training job: {json.dumps(result['job'])}")
    print(f"traffic: {json.dumps(result['counts'])}")
    print(f"episodes by status at the end: {json.dumps(result['episodes_by_status'])}")
    print(f"shutdown: {json.dumps(result['shutdown'])}")
    stored = result["stored_after_shutdown"]
    print(f"stored after shutdown: {json.dumps(stored)}")
    slog = result["service_log"]
    print(f"service log: {slog['lines']} lines, {slog['tracebacks']} tracebacks")
    errors = [e for e in result["non_2xx"] if e["class"] == "error"]
    problems = [f"{e['count']} x {e['route']} -> {e['status']}: {e['example']}" for e in errors]
    problems += [f"traffic thread died: {c}" for c in result["thread_crashes"]]
    if not result["shutdown"]["clean"]:
        problems.append(f"the service did not exit cleanly: {result['shutdown']}")
    stranded = {k: v for k, v in stored.get("episodes", {}).items() if k in ("queued", "running")}
    if stranded or "error" in stored:
        problems.append(f"episodes left unfinished by the shutdown: {stored}")
    if slog["tracebacks"]:
        problems.append(f"{slog['tracebacks']} tracebacks in the service log: {slog['tail']}")
    print("\nNON-DELIBERATE ERRORS:" if problems else "\nno non-deliberate errors")
    for p in problems:
        print(f"  {p}")
    print(flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=600.0, help="traffic time")
    parser.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples")
    parser.add_argument(
        "--churn-s", type=float, default=None, help="a session's life (default min(120, 1/4 run))"
    )
    parser.add_argument("--out", type=Path, help="also write the JSON summary here")
    args = parser.parse_args()
    churn = args.churn_s or min(120.0, args.duration_s / 4)
    load_start = os.getloadavg()
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        data_dir = Path(tmp) / "data"
        log_file = Path(tmp) / "service.log"
        proc = start_service(data_dir, port, log_file)
        db = (data_dir / "hybrid_agent.db").resolve()
        log(f"service pid {proc.pid} ready on {base_url}; {args.duration_s:g} s of traffic ...")
        stop, sampling = threading.Event(), threading.Event()
        traffic = Traffic(base_url, stop, churn)
        samples: list[dict[str, Any]] = []
        t0 = time.monotonic()
        sampler_thread = threading.Thread(
            target=sampler, args=(proc.pid, db, t0, args.sample_s, sampling, samples), daemon=True
        )
        sampler_thread.start()
        workers = [
            traffic.run_thread("session-0", lambda: traffic.session_client(0)),
            traffic.run_thread("session-1", lambda: traffic.session_client(1)),
            traffic.run_thread("submitter", traffic.submitter),
            traffic.run_thread("reader", traffic.reader),
            traffic.run_thread("analyst", traffic.analyst),
            traffic.run_thread("trainer", traffic.trainer),
        ]
        try:
            while time.monotonic() - t0 < args.duration_s:
                time.sleep(min(10.0, args.duration_s - (time.monotonic() - t0)))
                if proc.poll() is not None:
                    log(f"the service exited with {proc.returncode} during the run")
                    break
                log(f"  {time.monotonic() - t0:.0f} s: {dict(traffic.counts)}")
        finally:
            stop.set()
            for w in workers:
                w.join(timeout=35)
            elapsed = time.monotonic() - t0
            sampling.set()
            sampler_thread.join()
            alive = proc.poll() is None
            totals: dict[str, int] = {}
            if alive:
                with contextlib.suppress(OSError, KeyError, ValueError):  # it exited meanwhile
                    samples.append(sample(proc.pid, db, elapsed))
                with contextlib.suppress(httpx.HTTPError):
                    totals = episode_totals(base_url)
            shutdown = stop_service(proc) if alive else {"clean": False, "died": proc.returncode}
            slog = service_log(log_file)
            try:
                stored = stored_statuses(db)
            except sqlite3.Error as e:
                stored = {"error": {repr(e): 1}}
    non_2xx = error_rows(traffic.rec)
    result = {
        "benchmark": "soak",
        "machine": machine_info(threads=1),
        "load_avg_start": [round(x, 2) for x in load_start],
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
        "duration_s": round(elapsed, 1),
        "sample_s": args.sample_s,
        "churn_s": churn,
        "samples": samples,
        "warmup_s": warmup_s(elapsed),
        "growth": trend(samples, elapsed) if samples else {},
        "routes": route_stats(traffic.rec, elapsed),
        "non_2xx": non_2xx,
        "errors": sum(e["count"] for e in non_2xx if e["class"] == "error"),
        "deliberate": sum(e["count"] for e in non_2xx if e["class"] == "deliberate"),
        "counts": dict(traffic.counts),
        "job": traffic.job,
        "episodes_by_status": totals,
        "shutdown": shutdown,
        "stored_after_shutdown": stored,
        "service_log": slog,
        "thread_crashes": traffic.crashes,
    }
    report(result)
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    emit_json(result)


if __name__ == "__main__":
    main()
