"""JobSpec accepts every preset the executor defines, and builds that preset's config."""

from __future__ import annotations

import typing

import pytest
from pydantic import ValidationError

from hybrid_agent.executor.config import PRESET_ENVS, PRESETS
from hybrid_agent.training.spec import JobSpec, PresetName


def test_the_job_presets_are_the_executor_presets() -> None:
    # `hybrid-agent train --preset` offers PRESETS; a job must take each of them.
    assert set(typing.get_args(PresetName)) == set(PRESETS)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_a_job_of_each_preset_builds_its_config(name: str) -> None:
    spec = JobSpec(env_id=PRESET_ENVS[name], preset=name, total_steps=1000)
    assert spec.dqn_config() == PRESETS[name]


@pytest.mark.parametrize(
    ("env_id", "strategy", "problem"),
    [
        ("CartPole-v1", {"kind": "rules"}, "needs an Atari game to copy"),
        ("ALE/VideoPinball-v5", None, "needs a planner's strategies in training"),
    ],
)
def test_train_lookahead_without_what_it_needs_is_refused(
    env_id: str, strategy: dict[str, str] | None, problem: str
) -> None:
    with pytest.raises(ValidationError, match=problem) as raised:
        JobSpec(
            env_id=env_id,
            total_steps=1000,
            config={"train_lookahead": True},
            strategy=strategy,  # type: ignore[arg-type]
        )
    assert raised.value.errors()[0]["loc"] == ("config", "train_lookahead")


def test_train_lookahead_with_a_planner_on_an_atari_game_is_accepted() -> None:
    spec = JobSpec(
        env_id="ALE/VideoPinball-v5",
        total_steps=1000,
        config={"train_lookahead": True},
        strategy={"kind": "rules"},  # type: ignore[arg-type]
    )
    assert spec.dqn_config().train_lookahead


def test_the_train_command_asks_for_strategies_with_a_job(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from hybrid_agent.cli import COMMANDS, _parser, main
    from hybrid_agent.training import job_command

    argv = ["train", "--preset", "videopinball", "--set", "train_lookahead=true"]
    args = _parser(COMMANDS).parse_args([*argv, "--strategy", "rules", "--total-steps", "1000"])
    assert job_command.wanted(args)  # strategies run through the job system
    spec = JobSpec.model_validate(job_command.spec_from_args(args))
    assert spec.strategy is not None and spec.strategy.kind == "rules"
    assert spec.dqn_config().train_lookahead
    # without strategies, neither a plain run nor a job starts, and both say what is missing
    assert main(argv) == 2
    assert "add --strategy rules" in capsys.readouterr().err
    assert main([*argv, "--backend", "local"]) == 2
    assert "needs a planner's strategies" in capsys.readouterr().err
