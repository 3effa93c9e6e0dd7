"""DQNConfig: presets, files, overrides; a bad field gets an error that names it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hybrid_agent.envs import task_info
from hybrid_agent.executor import (
    PRESET_ENVS,
    ConfigError,
    DQNConfig,
    get_preset,
    load_config,
    parse_assignments,
)
from hybrid_agent.executor.config import GROUPS, PRESET_ENV_OVERRIDES
from hybrid_agent.planner import RulesPlanner


def _flat(config: DQNConfig) -> dict[str, object]:
    """``{"optimisation.learning_rate": ..., "reward_spec": ...}``: one entry per field."""
    out: dict[str, object] = {}
    for key, value in config.model_dump().items():
        if key in GROUPS:
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def test_videopinball_seed_preset_is_the_seed_configuration() -> None:
    cfg = get_preset("videopinball_seed")
    net, opt, explore = cfg.network, cfg.optimisation, cfg.exploration
    assert (net.kind, net.hidden_sizes, net.dueling) == ("nature_cnn", [512], True)
    assert (cfg.replay.buffer_size, opt.batch_size, opt.optimizer, opt.learning_rate) == (
        100_000,
        32,
        "rmsprop",
        2.5e-4,
    )
    assert (opt.gamma, explore.exploration_initial_eps, explore.exploration_final_eps) == (
        0.99,
        1.0,
        0.1,
    )
    assert (
        explore.exploration_steps,
        cfg.schedule.learning_starts,
        cfg.schedule.target_update_interval,
    ) == (50_000, 10_000, 1000)
    assert opt.tau == 1.0 and opt.loss == "huber" and opt.max_grad_norm is not None
    assert cfg.schedule.eval_epsilon == 0.05 and opt.double_dqn
    assert cfg.reward_spec is not None
    (term,) = cfg.reward_spec.terms
    assert (term.signal, term.weight) == ("life_lost", -100.0)
    assert PRESET_ENVS["videopinball"] == "ALE/VideoPinball-v5"


def test_videopinball_preset_is_the_measured_recipe() -> None:
    """The seed network and replay, with the learner changes issue 9's runs chose."""
    cfg, seed = get_preset("videopinball"), get_preset("videopinball_seed")
    changed = {k for k, v in _flat(cfg).items() if _flat(seed)[k] != v}
    assert changed == {
        "optimisation.optimizer",
        "optimisation.learning_rate",
        "optimisation.optimizer_eps",
        "replay.n_step",
        "optimisation.value_rescale",
        "optimisation.terminal_on_life_loss",
        "exploration.exploration_final_eps",
        "exploration.exploration_steps",
        "schedule.target_update_interval",
        "schedule.eval_episodes",
        "schedule.checkpoint_every",
        "reward_spec",
    }
    assert cfg.optimisation.value_rescale and cfg.optimisation.terminal_on_life_loss
    assert cfg.reward_spec is None
    assert PRESET_ENV_OVERRIDES["videopinball"] == {"nudge": 0}
    rules = RulesPlanner().reward_shaping(task_info("ALE/VideoPinball-v5")).value
    assert all(t.signal == "action" for t in rules.terms)  # the planner's fix for nudging


def test_cartpole_preset_evaluates_greedily_with_20_episodes() -> None:
    cfg = get_preset("cartpole")
    assert cfg.network.kind == "mlp" and cfg.schedule.eval_epsilon == 0.0
    assert cfg.schedule.eval_episodes == 20
    assert cfg.reward_spec is None and PRESET_ENVS["cartpole"] == "CartPole-v1"


def test_every_field_is_described() -> None:
    missing = [name for name, f in DQNConfig.model_fields.items() if not f.description]
    for group, model in GROUPS.items():
        missing += [f"{group}.{n}" for n, f in model.model_fields.items() if not f.description]
    assert missing == []


def test_unknown_field_is_named_with_a_suggestion() -> None:
    with pytest.raises(
        ConfigError, match=r"lerning_rate: unknown field \(did you mean 'learning_rate'\?\)"
    ):
        load_config({"lerning_rate": 1e-3})


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        (
            "learning_rate",
            5.0,
            r"learning_rate: Input should be less than or equal to 1 \(got 5.0\)",
        ),
        ("gamma", -0.1, r"gamma: Input should be greater than or equal to 0"),
        ("batch_size", 0, r"batch_size: Input should be greater than or equal to 1"),
        ("network", "resnet", r"network: Input should be 'mlp' or 'nature_cnn'"),
        ("network.kind", "resnet", r"network\.kind: Input should be 'mlp' or 'nature_cnn'"),
        ("optimisation.gamma", 2, r"optimisation\.gamma: Input should be less than or equal"),
        ("hidden_sizes", [64, 0], r"hidden_sizes\[1\]: Input should be greater than or equal to 1"),
        (
            "exploration_final_eps",
            2,
            r"exploration_final_eps: Input should be less than or equal to 1",
        ),
    ],
)
def test_out_of_range_field_is_named(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config({field: value})


def test_nested_reward_spec_errors_name_the_path() -> None:
    bad = {"reward_spec": {"terms": [{"signal": "life_lost", "weight": 1e9}]}}
    with pytest.raises(ConfigError, match=r"reward_spec\.terms\[0\]\.weight"):
        load_config(bad)


def test_cross_field_rule() -> None:
    with pytest.raises(ConfigError, match=r"batch_size \(64\) must not exceed buffer_size \(10\)"):
        load_config({"batch_size": 64, "buffer_size": 10})


def test_preset_file_and_overrides_layer_in_order(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text('preset = "videopinball"\nlearning_rate = 1e-4\nbatch_size = 64\n')
    cfg = load_config(toml, batch_size=16)
    assert cfg.network.kind == "nature_cnn" and cfg.optimisation.learning_rate == 1e-4
    assert cfg.optimisation.batch_size == 16
    as_json = tmp_path / "run.json"
    as_json.write_text(json.dumps({"preset": "cartpole", "gamma": 0.9}))
    cfg = load_config(as_json)
    assert cfg.optimisation.gamma == 0.9
    assert cfg.network.hidden_sizes == get_preset("cartpole").network.hidden_sizes
    assert load_config(get_preset("cartpole"), n_step=3).replay.n_step == 3


def test_file_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"config file .*missing\.json"):
        load_config(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_config(broken)
    with pytest.raises(ConfigError, match="unknown preset 'pong'"):
        load_config({"preset": "pong"})


def test_parse_assignments_reads_json_values() -> None:
    parsed = parse_assignments(["learning_rate=1e-3", "hidden_sizes=[64, 64]", "optimizer=rmsprop"])
    assert parsed == {"learning_rate": 1e-3, "hidden_sizes": [64, 64], "optimizer": "rmsprop"}
    assert load_config({"preset": "cartpole"}, **parsed).network.hidden_sizes == [64, 64]
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_assignments(["learning_rate"])


def test_config_round_trips_through_json() -> None:
    cfg = get_preset("videopinball")
    assert DQNConfig.model_validate_json(cfg.model_dump_json()) == cfg


def test_exploration_horizon() -> None:
    assert get_preset("videopinball_seed").exploration_horizon(1_000_000) == 50_000
    assert get_preset("videopinball").exploration_horizon(1_000_000) == 100_000
    fractional = load_config({"exploration_steps": None, "exploration_fraction": 0.25})
    assert fractional.exploration_horizon(40_000) == 10_000


def test_bf16_auto_follows_the_cpu_and_explicit_values_win(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from hybrid_agent.executor.config import bf16_enabled

    assert load_config({"preset": "videopinball"}).network.bf16 == "auto"
    for native in (True, False):
        monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda n=native: n)
        assert bf16_enabled(load_config({"preset": "videopinball"})) is native
        assert bf16_enabled(load_config({"preset": "videopinball"}, bf16=True)) is True
        assert bf16_enabled(load_config({"preset": "videopinball"}, bf16=False)) is False
    with pytest.raises(ConfigError, match="bf16"):
        load_config({"preset": "videopinball"}, bf16="sometimes")
