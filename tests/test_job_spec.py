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


def test_a_removed_option_is_refused_naming_it_and_its_measurement() -> None:
    with pytest.raises(ValidationError, match="option removed") as raised:
        JobSpec(env_id="ALE/VideoPinball-v5", total_steps=1000, config={"train_lookahead": True})
    (error,) = raised.value.errors()
    assert error["loc"] == ("config", "train_lookahead")
    assert "benchmarks/RESULTS.md" in error["msg"]


@pytest.mark.parametrize(
    ("config", "loc"),
    [
        ({"learning_rate": 5}, ("config", "learning_rate")),
        ({"optimisation.learning_rate": 5}, ("config", "optimisation.learning_rate")),
        ({"optimisation": {"learning_rate": 5}}, ("config", "optimisation", "learning_rate")),
        ({"buffer_size": 10, "replay": {"buffer_size": 10}}, ("config", "replay.buffer_size")),
    ],
)
def test_config_errors_name_the_key_as_the_job_spelled_it(
    config: dict[str, object], loc: tuple[str, ...]
) -> None:
    with pytest.raises(ValidationError) as raised:
        JobSpec(env_id="CartPole-v1", total_steps=1000, config=config)
    assert [e["loc"] for e in raised.value.errors()] == [loc]


def test_flat_and_grouped_overrides_build_the_same_config() -> None:
    flat = JobSpec(env_id="CartPole-v1", total_steps=1000, config={"buffer_size": 5000})
    grouped = JobSpec(
        env_id="CartPole-v1", total_steps=1000, config={"replay": {"buffer_size": 5000}}
    )
    assert flat.dqn_config() == grouped.dqn_config()
    assert flat.dqn_config().replay.buffer_size == 5000
    # the preset's other replay fields stay (a group merges field by field)
    assert flat.dqn_config().replay.n_step == PRESETS["cartpole"].replay.n_step


def test_the_train_command_asks_for_strategies_with_a_job(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from hybrid_agent.cli import COMMANDS, _parser, main
    from hybrid_agent.commands import job as job_command

    argv = ["train", "--preset", "videopinball", "--set", "guide_margin=0.8"]
    argv += ["--set", "replay.buffer_size=5000"]
    args = _parser(COMMANDS).parse_args([*argv, "--strategy", "rules", "--total-steps", "1000"])
    assert job_command.wanted(args)  # strategies run through the job system
    spec = JobSpec.model_validate(job_command.spec_from_args(args))
    assert spec.strategy is not None and spec.strategy.kind == "rules"
    config = spec.dqn_config()
    assert config.optimisation.guide_margin == 0.8 and config.replay.buffer_size == 5000
    # a removed option starts neither a plain run nor a job, and both say why
    removed = ["train", "--preset", "cartpole", "--set", "train_lookahead=true"]
    assert main(removed) == 2
    assert "train_lookahead: option removed" in capsys.readouterr().err
    assert main([*removed, "--backend", "local"]) == 2
    assert "train_lookahead: option removed" in capsys.readouterr().err
