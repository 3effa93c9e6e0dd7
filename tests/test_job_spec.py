"""JobSpec accepts every preset the executor defines, and builds that preset's config."""

from __future__ import annotations

import typing

import pytest

from hybrid_agent.executor.config import PRESET_ENVS, PRESETS
from hybrid_agent.training.spec import JobSpec, PresetName


def test_the_job_presets_are_the_executor_presets() -> None:
    # `hybrid-agent train --preset` offers PRESETS; a job must take each of them.
    assert set(typing.get_args(PresetName)) == set(PRESETS)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_a_job_of_each_preset_builds_its_config(name: str) -> None:
    spec = JobSpec(env_id=PRESET_ENVS[name], preset=name, total_steps=1000)
    assert spec.dqn_config() == PRESETS[name]
