"""``benchmarks.arm_power``: arms files, the bootstrap power, the normal approximation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks.arm_power import arm_games, main, normal_games, power


def _arms_file(tmp_path: Path, **arms: list[float]) -> Path:
    path = tmp_path / "arms.json"
    path.write_text(json.dumps({"arms": {k: {"returns": v} for k, v in arms.items()}}))
    return path


def test_arm_games_reads_one_arm_and_names_what_is_wrong(tmp_path: Path) -> None:
    path = _arms_file(tmp_path, hierarchical=[1.0, 2.0], planner_only=[3.0])
    assert arm_games(f"{path}:hierarchical") == [1.0, 2.0]
    with pytest.raises(ValueError, match="no arm 'executor'; it has"):
        arm_games(f"{path}:executor")
    with pytest.raises(ValueError, match="expected FILE:ARM"):
        arm_games(str(path))
    with pytest.raises(ValueError, match="cannot read"):
        arm_games(f"{tmp_path / 'missing.json'}:hierarchical")


def test_power_is_full_for_separated_arms_and_near_alpha_for_equal_ones() -> None:
    low = [float(x) for x in range(100, 130)]
    high = [x + 1000.0 for x in low]
    assert power(high, low, 10, reps=200, seed=0) == (1.0, 1.0)
    assert power(low, high, 10, reps=200, seed=0) == (0.0, 0.0)  # only "A above B" counts
    # The same games on both sides: A comes out above B at p < 0.05 in about 2.5% of draws.
    same_t, same_u = power(low, low, 30, reps=1000, seed=1)
    assert same_t < 0.06 and same_u < 0.06


def test_normal_games_follows_the_formula() -> None:
    a, b = [0.0, 2.0, 4.0], [0.0, 0.0, 0.0]  # d = 2, variances 4 and 0
    expected = (1.959964 + 0.841621) ** 2 * 4.0 / 4.0
    assert normal_games(a, b) == pytest.approx(expected)
    assert math.isinf(normal_games(b, a))


def test_main_prints_a_table_and_a_json_last_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _arms_file(tmp_path, hierarchical=[5.0, 6.0, 7.0, 8.0], planner_only=[1.0, 2.0, 3.0])
    argv = ["--a", f"{path}:hierarchical", "--b", f"{path}:planner_only"]
    assert main([*argv, "--games", "4,8", "--reps", "50"]) == 0
    result = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert [r["games"] for r in result["power"]] == [4, 8]
    assert result["a_games"] == 4 and result["b_games"] == 3
    assert result["a_mean"] == 6.5 and result["power"][1]["welch_power"] > 0.9
    with pytest.raises(SystemExit):
        main([*argv, "--games", "1"])
