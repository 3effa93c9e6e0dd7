"""`benchmarks.update_profile`: each layer of the Atari CNN is timed, and the sums say how much
of our update's arithmetic SB3's (one forward fewer) does."""

from __future__ import annotations

import json

import pytest

from benchmarks import update_profile


def test_arithmetic_counts_three_forwards_for_ours_and_two_for_sb3() -> None:
    rows = [
        {"layer": "a", "forward_ms": 1.0, "forward_backward_ms": 3.0},
        {"layer": "b", "forward_ms": 2.0, "forward_backward_ms": 7.0},
    ]
    sums = update_profile.arithmetic(rows)
    assert sums["forward_ms"] == 3.0 and sums["backward_ms"] == 7.0
    assert sums["ours_layers_ms"] == 16.0 and sums["sb3_layers_ms"] == 13.0
    assert sums["sb3_arithmetic_ratio"] == pytest.approx(13 / 16)


def test_every_layer_of_the_network_is_timed(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--batch-size", "4", "--updates", "1", "--no-compile", "--set", "bf16=false"]
    assert update_profile.main(argv) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    names = [r["layer"] for r in result["layers"]]
    # the preset's Nature CNN: three convolutions, then its one hidden layer of 512
    assert names == [
        "Conv2d (32, 4, 8, 8)",
        "Conv2d (64, 32, 4, 4)",
        "Conv2d (64, 64, 3, 3)",
        "Linear (512, 3136)",
    ]
    assert all(r["forward_ms"] > 0 and r["forward_backward_ms"] > 0 for r in result["layers"])
    # the JSON's sums are `arithmetic` of its rows (the timings themselves depend on the load)
    for key, value in update_profile.arithmetic(result["layers"]).items():
        assert result[key] == pytest.approx(value)
