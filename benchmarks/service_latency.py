"""Act latency over HTTP: 1, 8 and 32 concurrent clients, CartPole and Video Pinball executors.

    python -m benchmarks.service_latency [--clients 1 8 32] [--seconds 5] [--envs cartpole vp]

Starts ``hybrid-agent serve`` in its own process (fresh data directory, SQLite, uvicorn at log
level warning so no access log is written, torch on one thread) and drives
``POST /v1/sessions/{id}/act`` from this process. Each client opens its own client-side session
and sends its next request as soon as the previous answer has arrived (closed loop, one
keep-alive connection per client). CartPole observations are JSON lists of 4 floats; Video
Pinball observations are real (4, 84, 84) uint8 stacks sent as ``observation_b64`` (37.6 KB per
request). The load generator is a minimal HTTP/1.1 client on asyncio streams, so that the
numbers measure the service rather than a client library's overhead; every answer's status is
checked. Latency is per request, from writing it to having read the whole answer.

CartPole uses the shipped ``cartpole-dqn`` executor and Video Pinball the shipped
``videopinball-dqn`` (a dueling Nature CNN) when they are registered, an untrained network of
the same preset otherwise.

``--batching on off`` (the default) runs every case against two servers one after the other:
one with the act batcher (the default settings: acts of different sessions of one CNN model
that arrive together share one forward, ``hybrid_agent/serving/batching.py``) and one without
it (``HYBRID_AGENT_ACT_BATCH_MAX=1``: one forward per request on the event loop, as before the
batcher), and prints each batched case's req/s and p99 as a ratio of the unbatched one.
``--batching always`` adds a server whose batcher takes every act, a lone session's too
(``HYBRID_AGENT_ACT_BATCH_ALONE_MS=0``: how the batcher served before lone sessions acted
without it).
Targets at 8 clients on CartPole (issue 4): p50 <= 3 ms, p99 <= 10 ms, >= 500 requests/s.
Targets of the batched Video Pinball path (issue 13): >= 3x the unbatched req/s at 8 and 32
clients, p99 <= 20 ms at 8 clients; CartPole at 1 client no slower than unbatched.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np

from benchmarks.common import REPO_ROOT, describe, emit_json, log, machine_info, print_table

ENVS = {"cartpole": "CartPole-v1", "vp": "ALE/VideoPinball-v5"}
TARGETS = {"clients": 8, "p50_ms": 3.0, "p99_ms": 10.0, "rps": 500.0}
BATCHED_TARGETS = {"vp_rps_ratio": 3.0, "vp_p99_ms_8_clients": 20.0, "cartpole_1_client_ratio": 1.0}
MODES = {
    "on": {},
    "off": {"HYBRID_AGENT_ACT_BATCH_MAX": "1"},
    # The batcher as it was before a lone session acted without it: every act goes through it.
    "always": {"HYBRID_AGENT_ACT_BATCH_ALONE_MS": "0"},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    data_dir: Path,
    port: int,
    extra_env: dict[str, str] | None = None,
    *,
    stderr: IO[bytes] | None = None,
) -> subprocess.Popen[bytes]:
    """``hybrid-agent serve`` on ``port`` in its own process, once ``/readyz`` answers 200
    (torch on one thread, log level warning; ``stderr`` where its log goes)."""
    env = {
        **os.environ,
        "HYBRID_AGENT_TORCH_THREADS": "1",
        "HYBRID_AGENT_DATA_DIR": str(data_dir),
        **(extra_env or {}),
    }
    command = [sys.executable, "-m", "api.cli", "serve", "--port", str(port)]
    proc = subprocess.Popen(
        [*command, "--log-level", "warning"], cwd=REPO_ROOT, env=env, stderr=stderr
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server did not become ready within 120 s")


def observations(env_id: str, n: int = 64) -> list[dict[str, Any]]:
    """Request bodies with real observations from a random agent."""
    from hybrid_agent.envs import make_env

    env = make_env(env_id, seed=0)
    obs, _ = env.reset(seed=0)
    bodies = []
    for _ in range(n):
        if obs.dtype == np.uint8:
            bodies.append({"observation_b64": base64.b64encode(obs.tobytes()).decode()})
        else:
            bodies.append({"observation": obs.tolist()})
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return bodies


def request_bytes(path: str, body: dict[str, Any], port: int) -> bytes:
    payload = json.dumps(body).encode()
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {len(payload)}\r\n\r\n"
    )
    return head.encode() + payload


async def read_response(reader: asyncio.StreamReader) -> int:
    """Read one HTTP/1.1 response with a Content-Length; return its status code."""
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    length = next(
        int(line.split(":", 1)[1]) for line in lines if line.lower().startswith("content-length:")
    )
    await reader.readexactly(length)
    return status


class Window:
    """Clients warm up, then all measure over the same window of ``seconds``."""

    def __init__(self, clients: int, seconds: float) -> None:
        self.clients, self.seconds = clients, seconds
        self.warmed = 0
        self.all_warm = asyncio.Event()
        self.go = asyncio.Event()
        self.start = self.stop = 0.0

    async def ready(self) -> None:
        self.warmed += 1
        if self.warmed == self.clients:
            self.all_warm.set()
        await self.go.wait()

    async def open(self) -> None:
        await self.all_warm.wait()
        self.start = time.perf_counter()
        self.stop = self.start + self.seconds
        self.go.set()


async def client(port: int, requests: list[bytes], window: Window, warmup: int) -> list[float]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    async def one(i: int) -> float:
        start = time.perf_counter()
        writer.write(requests[i % len(requests)])
        await writer.drain()
        status = await read_response(reader)
        if status != 200:
            raise RuntimeError(f"HTTP {status}")
        return time.perf_counter() - start

    latencies: list[float] = []
    try:
        for i in range(warmup):
            await one(i)
        await window.ready()
        i = warmup
        while time.perf_counter() < window.stop:
            latencies.append(await one(i))
            i += 1
    finally:
        writer.close()
    return latencies


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def measure(
    port: int, env_id: str, clients: int, seconds: float, server_pid: int
) -> dict[str, Any]:
    bodies = observations(env_id)
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=60) as http:
        sessions = []
        for _ in range(clients):
            r = await http.post("/v1/sessions", json={"env_id": env_id, "seed": 0})
            r.raise_for_status()
            sessions.append(r.json())
        payloads = [[request_bytes(s["links"]["act"], b, port) for b in bodies] for s in sessions]
        # Warm-up requests (plans compiled, caches and allocator settled) are not measured.
        window = Window(clients, seconds)
        tasks = [asyncio.create_task(client(port, p, window, warmup=50)) for p in payloads]
        await window.open()
        cpu_start = cpu_seconds(server_pid)
        results = await asyncio.gather(*tasks)
        elapsed = time.perf_counter() - window.start
        server_cpu = cpu_seconds(server_pid) - cpu_start
        for s in sessions:
            await http.delete(s["links"]["self"])
    stats = describe([x * 1000 for r in results for x in r])
    measured = sum(len(r) for r in results)
    return {
        "env_id": env_id,
        "model": sessions[0]["model"],
        "untrained": sessions[0]["untrained"],
        "clients": clients,
        "requests": measured,
        "p50_ms": stats["median"],
        "p99_ms": stats["p99"],
        "mean_ms": stats["mean"],
        "rps": measured / elapsed,
        # CPU the server process spent per request: less sensitive to a busy machine than
        # latency, which includes waiting for a core.
        "server_cpu_us_per_request": server_cpu / max(measured, 1) * 1e6,
        "request_bytes": len(payloads[0][0]),
    }


def run_cases(args: argparse.Namespace, mode: str) -> list[dict[str, Any]]:
    """Every (env, clients) case against a fresh server with act batching ``mode``."""
    port = free_port()
    rows = []
    with tempfile.TemporaryDirectory(prefix="service-latency-") as tmp:
        server = start_server(Path(tmp) / "data", port, MODES[mode])
        try:
            for name in args.envs:
                for n in args.clients:
                    log(f"batching {mode}, {name}: {n} clients for {args.seconds:g} s ...")
                    row = asyncio.run(measure(port, ENVS[name], n, args.seconds, server.pid))
                    rows.append({"batching": mode, **row})
        finally:
            server.terminate()
            server.wait(timeout=60)
    return rows


def ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each batched case (``on``, ``always``) beside the unbatched one of the same env and
    client count."""
    off = {(r["env_id"], r["clients"]): r for r in rows if r["batching"] == "off"}
    out = []
    for r in rows:
        peer = off.get((r["env_id"], r["clients"]))
        if r["batching"] != "off" and peer is not None:
            out.append(
                {
                    "batching": r["batching"],
                    "env_id": r["env_id"],
                    "clients": r["clients"],
                    "rps_ratio": r["rps"] / peer["rps"],
                    "p99_ms_on": r["p99_ms"],
                    "p99_ms_off": peer["p99_ms"],
                }
            )
    return out


def batched_verdict(compared: list[dict[str, Any]]) -> bool | None:
    served = [c for c in compared if c["batching"] == "on"]  # the default settings' server
    vp = {c["clients"]: c for c in served if c["env_id"] == ENVS["vp"]}
    cartpole = {c["clients"]: c for c in served if c["env_id"] == ENVS["cartpole"]}
    if not ({8, 32} <= vp.keys() and 1 in cartpole):
        return None  # not every case of the targets was run
    return (
        all(vp[n]["rps_ratio"] >= BATCHED_TARGETS["vp_rps_ratio"] for n in (8, 32))
        and vp[8]["p99_ms_on"] <= BATCHED_TARGETS["vp_p99_ms_8_clients"]
        and cartpole[1]["rps_ratio"] >= BATCHED_TARGETS["cartpole_1_client_ratio"]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--seconds", type=float, default=5.0, help="Measured time per case.")
    parser.add_argument("--envs", nargs="+", choices=sorted(ENVS), default=["cartpole", "vp"])
    parser.add_argument(
        "--batching",
        nargs="+",
        choices=sorted(MODES),
        default=["on", "off"],
        help="servers to measure: with the act batcher (on, the default settings), without "
        "it (off), or with it for every act, a lone session's too (always: alone_ms 0)",
    )
    args = parser.parse_args()
    rows = [row for mode in args.batching for row in run_cases(args, mode)]
    print_table(
        "POST /v1/sessions/{id}/act over HTTP (closed loop, keep-alive, one session per client)",
        [
            "batching",
            "env",
            "model",
            "clients",
            "requests",
            "p50 ms",
            "p99 ms",
            "mean ms",
            "req/s",
            "cpu us",
        ],
        [
            [
                r["batching"],
                r["env_id"],
                r["model"] or "untrained",
                r["clients"],
                r["requests"],
                r["p50_ms"],
                r["p99_ms"],
                r["mean_ms"],
                r["rps"],
                r["server_cpu_us_per_request"],
            ]
            for r in rows
        ],
    )
    compared = ratios(rows)
    if compared:
        print_table(
            "batched vs unbatched, same run",
            ["batching", "env", "clients", "req/s ratio", "p99 ms batched", "p99 ms off"],
            [
                [
                    c["batching"],
                    c["env_id"],
                    c["clients"],
                    c["rps_ratio"],
                    c["p99_ms_on"],
                    c["p99_ms_off"],
                ]
                for c in compared
            ],
        )
    target_row = next(
        (
            r
            for r in rows
            if r["env_id"] == ENVS["cartpole"]
            and r["clients"] == TARGETS["clients"]
            and r["batching"] == args.batching[0]
        ),
        None,
    )
    meets = None
    if target_row is not None:
        meets = (
            target_row["p50_ms"] <= TARGETS["p50_ms"]
            and target_row["p99_ms"] <= TARGETS["p99_ms"]
            and target_row["rps"] >= TARGETS["rps"]
        )
    emit_json(
        {
            "benchmark": "service_latency",
            "machine": machine_info(threads=1),
            "seconds_per_case": args.seconds,
            "results": rows,
            "batched_vs_unbatched": compared,
            "targets": TARGETS,
            "batched_targets": BATCHED_TARGETS,
            "meets_targets_cartpole_8_clients": meets,
            "meets_batched_targets": batched_verdict(compared),
        }
    )


if __name__ == "__main__":
    main()
