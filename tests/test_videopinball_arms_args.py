"""benchmarks.videopinball_arms: the planner settings are checked before any game is played."""

from __future__ import annotations

import pytest

from benchmarks.videopinball_arms import _planner, parse_args


@pytest.mark.parametrize(
    ("flag", "value"), [("--zone-epsilon", "1.5"), ("--flip-eta", "9"), ("--tiebreak-bias", "0")]
)
def test_a_bad_planner_setting_is_refused_at_parse_time(
    flag: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        parse_args([flag, value])
    assert "must be in" in capsys.readouterr().err  # the planner's own message


def test_the_settings_reach_the_planner() -> None:
    planner = _planner(parse_args(["--zone-epsilon", "0", "--flip-eta", "2"]))
    assert (planner.zone_epsilon, planner.flip_eta) == (0.0, 2.0)
    default = _planner(parse_args([]))
    assert (default.zone_epsilon, default.flip_eta) == (None, None)
