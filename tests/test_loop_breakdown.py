"""`benchmarks.loop_breakdown`: the parts of a training env step add up to its bound."""

from __future__ import annotations

import json

import pytest

from benchmarks import loop_breakdown


def test_the_parts_add_up_to_the_bound(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--preset", "cartpole", "--steps", "60", "--updates", "3", "--threads", "1"]
    assert loop_breakdown.main([*argv, "--set", "batch_size=16"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["benchmark"] == "loop_breakdown" and result["batch_size"] == 16
    parts = ["env_step_ms", "act_ms", "replay_add_ms", "sample_ms", "update_ms"]
    assert all(result[p] > 0 for p in parts)
    per_round = result["gradient_steps"] / result["train_freq"]
    per_step = [result[p] * (per_round if p in ("sample_ms", "update_ms") else 1) for p in parts]
    assert result["bound_sps"] == pytest.approx(1000 / sum(per_step))
    assert sum(result["shares"].values()) == pytest.approx(1.0)
    assert result["shares"]["update_ms"] == pytest.approx(per_step[-1] / sum(per_step))
