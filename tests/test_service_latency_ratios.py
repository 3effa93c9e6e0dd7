"""`benchmarks.service_latency`: each batched server's case is compared with the unbatched one of
the same env and client count, and the issue-13 verdict reads the default server only."""

from __future__ import annotations

from typing import Any

from benchmarks.service_latency import ENVS, MODES, batched_verdict, ratios


def row(mode: str, env: str, clients: int, rps: float, p99: float) -> dict[str, Any]:
    return {"batching": mode, "env_id": ENVS[env], "clients": clients, "rps": rps, "p99_ms": p99}


def test_every_batched_mode_is_compared_with_the_unbatched_server() -> None:
    assert set(MODES) == {"on", "off", "always"}
    rows = [
        row("off", "vp", 8, 400.0, 40.0),
        row("on", "vp", 8, 1200.0, 18.0),
        row("always", "vp", 8, 600.0, 22.0),
        row("on", "vp", 1, 300.0, 4.0),  # no unbatched peer: not compared
    ]
    compared = {(c["batching"], c["clients"]): c for c in ratios(rows)}
    assert set(compared) == {("on", 8), ("always", 8)}
    assert compared["on", 8]["rps_ratio"] == 3.0
    assert (compared["always", 8]["p99_ms_on"], compared["always", 8]["p99_ms_off"]) == (22.0, 40.0)


def test_the_verdict_is_the_default_servers_whatever_the_always_mode_shows() -> None:
    def rows_for(mode: str, vp_rps: float) -> list[dict[str, Any]]:
        return [
            row(mode, "vp", 8, vp_rps, 15.0),
            row(mode, "vp", 32, vp_rps, 40.0),
            row(mode, "cartpole", 1, 1000.0, 1.0),
        ]

    off = [row("off", "vp", 8, 100.0, 50.0), row("off", "vp", 32, 100.0, 90.0)]
    off.append(row("off", "cartpole", 1, 1000.0, 1.0))
    assert batched_verdict(ratios(off + rows_for("on", 300.0) + rows_for("always", 100.0)))
    assert not batched_verdict(ratios(off + rows_for("on", 200.0) + rows_for("always", 900.0)))
    assert batched_verdict(ratios(off + rows_for("always", 900.0))) is None  # no default server
