"""The peer study's bookkeeping: result files round-trip, a resumed run drops what followed its
checkpoint, and the report's numbers are the ones a hand computation gives."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks.peer_learning import AGENTS, GAMES, Point, RunResult, load_result
from benchmarks.peer_report import SEEDS, area, summarise
from benchmarks.peer_sb3 import sb3_hyperparameters


def _run(agent: str, seed: int, finals: list[float], complete: bool = True) -> RunResult:
    r = RunResult(
        agent, "breakout", seed, steps=50_000, eval_every=25_000, eval_episodes=2, threads=1
    )
    r.points = [
        Point(0, 0.0, [0.0, 0.0]),
        Point(25_000, 100.0, [2.0, 4.0]),
        Point(50_000, 200.0, finals),
    ]
    r.complete = complete
    return r


def test_a_result_file_round_trips_and_a_resume_keeps_what_its_checkpoint_had(
    tmp_path: Path,
) -> None:
    run = _run("ours", 0, [10.0, 20.0])
    run.checkpoint_clock = (25_000, 100.0)
    run.save(tmp_path)
    again = load_result(tmp_path, "ours", "breakout", 0)
    assert again is not None and again.to_json() == run.to_json()
    assert json.loads((tmp_path / "ours-breakout-s0.json").read_text())["final_mean"] == 15.0
    again.keep_until(25_000)
    assert [p.step for p in again.points] == [0, 25_000]
    assert again.resumed_seconds(25_000) == 100.0
    assert math.isnan(again.resumed_seconds(50_000))  # no clock recorded there: unknown


def test_the_report_computes_means_intervals_and_areas_by_hand() -> None:
    runs = [
        _run("ours", s, f).to_json()
        for s, f in ((0, [10.0, 20.0]), (1, [30.0, 40.0]), (2, [50.0, 60.0]))
    ]
    runs.append(_run("ours", 3, [1e6, 1e6], complete=False).to_json())  # still going: left out
    row = summarise(runs)[("ours", "breakout")]
    assert (row["seeds_complete"], row["seeds_running"]) == (3, 1)
    assert row["final_mean"] == pytest.approx(35.0)  # the seeds' means 15, 35, 55
    assert row["final_ci95"] == pytest.approx(4.303 * 20.0 / math.sqrt(3))  # sd of 15, 35, 55
    # Seed 0: trapezoids (0+3)/2 * 25k + (3+15)/2 * 25k = 262,500, over 50k: 5.25
    assert area(runs[0]["points"], 50_000) == pytest.approx(5.25)


def test_the_sb3_budget_scaling_and_the_agents_are_as_documented() -> None:
    h = sb3_hyperparameters(250_000)
    assert h["exploration_fraction"] * 250_000 == pytest.approx(25_000)
    assert (h["learning_starts"], h["buffer_size"], h["target_update_interval"]) == (
        10_000,
        100_000,
        1000,
    )
    assert {a.kind for a in AGENTS.values()} == {"ours", "sb3"}
    assert [n for n, a in AGENTS.items() if a.guided] == ["ours_guided"]
    assert GAMES["videopinball"].overrides == {"nudge": 0}  # the shipped executor's six actions


def test_the_atari_100k_game_is_evaluated_as_bbf_is_and_says_so() -> None:
    # BBF's evaluation epsilon (bbf/configs/BBF.gin: 0.001); the study's own games keep 0.05.
    assert GAMES["breakout100k"].eval_epsilon == 0.001
    assert GAMES["breakout100k"].overrides == {"repeat_action_probability": 0.0}
    assert {GAMES[g].eval_epsilon for g in ("videopinball", "breakout")} == {0.05}
    result = RunResult("ours", "breakout100k", 0, 100_000, 25_000, 100, 1)
    assert result.to_json()["eval_epsilon"] == 0.001


def test_the_atari_100k_game_is_evaluated_at_the_end_only() -> None:
    from benchmarks.common import TrainClock
    from benchmarks.peer_learning import Evaluations

    short = Evaluations(
        RunResult("ours", "breakout100k", 0, 100_000, 100_000, 100, 1), Path(), TrainClock()
    )
    assert [short.due(s) for s in (0, 50_000, 100_000)] == [False, False, True]
    usual = Evaluations(
        RunResult("ours", "breakout", 0, 50_000, 25_000, 10, 1), Path(), TrainClock()
    )
    assert [usual.due(s) for s in (0, 10_000, 25_000, 50_000)] == [True, False, True, True]


def test_the_registered_decisions_follow_their_rule() -> None:
    from benchmarks.peer_report import decisions

    def runs(agent: str, base: float, complete: bool = True) -> list[dict]:
        # ten final games per seed: base + seed + 0..9, so every game of a higher base wins
        return [
            _run(agent, s, [base + s + i for i in range(10)], complete).to_json() for s in SEEDS
        ]

    everything = (
        runs("ours", 100.0)
        + runs("ours_per", 1000.0)  # every game above the preset's
        + runs("ours_qr", 100.0)  # the same games
        + runs("ours_de", 0.0, complete=False)  # still going
        + runs("sb3", 50.0)
    )
    decided = decisions(everything)
    assert decided["ours_per vs ours / breakout"]["verdict"].startswith("helps")
    assert decided["ours_per vs ours / breakout"]["mann_whitney_p"] < 1e-6
    same = decided["ours_qr vs ours / breakout"]
    assert same["mann_whitney_p"] == 1.0 and same["verdict"].startswith("neutral")
    assert "waiting" in decided["ours_de vs ours / breakout"]
    shipped = decided["ours vs sb3 / breakout"]  # Breakout's shipped agent is the preset
    assert shipped["ratio"] == pytest.approx((100 + 1 + 4.5) / (50 + 1 + 4.5))
    assert shipped["met"] is True  # 105.5 / 55.5 = 1.90
    close = decisions(runs("ours", 100.0) + runs("sb3", 90.0))["ours vs sb3 / breakout"]
    assert close["ratio"] == pytest.approx(105.5 / 95.5) and close["met"] is False
