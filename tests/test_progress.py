"""Progress bars (tqdm, silent off a TTY) and the hparams record of a training run."""

from __future__ import annotations

import builtins
import io
import json
from pathlib import Path
from typing import Any

import pytest

from hybrid_agent.commands.job import JobProgress
from hybrid_agent.executor import DQN, EnvSpec, load_config
from hybrid_agent.executor.metrics import (
    HPARAMS_FILE,
    MetricsLogger,
    ProgressLine,
    flatten_hparams,
    read_metrics,
)

TINY = {
    "preset": "cartpole",
    "hidden_sizes": [16],
    "learning_starts": 64,
    "train_freq": 8,
    "gradient_steps": 1,
    "batch_size": 16,
    "buffer_size": 1000,
    "target_update_interval": 32,
    "exploration_steps": 200,
    "eval_every": 0,
    "log_every": 100,
}


class FakeTTY(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_learn_with_a_progress_bar_writes_nothing_to_a_non_tty_stderr(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    dqn = DQN(config=load_config(TINY), env=EnvSpec("CartPole-v1"), seed=0, run_dir=tmp_path)
    try:
        dqn.learn(300, progress_bar=True)
    finally:
        dqn.close()
    err = capsys.readouterr().err
    assert "\r" not in err
    assert "steps" not in err  # no bar at all, not a bar without carriage returns
    assert dqn.num_timesteps == 300


def test_the_progress_line_draws_a_tqdm_bar_with_the_run_s_figures_on_a_tty() -> None:
    out = FakeTTY()
    line = ProgressLine(1000, initial=100, file=out)
    assert not line.disabled
    line.show(100, 123.4, None, 0.5)
    line.show(1000, 250.0, 21.5, 0.05)
    line.close()
    drawn = out.getvalue()
    assert "\r" in drawn  # tqdm redraws in place
    last = drawn.rsplit("\r", 1)[-1]
    assert "1000/1000 steps" in last
    assert "250.0 sps" in last and "return 21.5" in last and "eps 0.050" in last


def test_the_progress_line_is_silent_off_a_tty() -> None:
    out = io.StringIO()
    line = ProgressLine(50, file=out)
    assert line.disabled
    for step in range(1, 51):
        line.show(step, 10.0, 1.0, 0.1)
    line.close()
    assert out.getvalue() == ""


PROGRESS = {
    "step": 40,
    "total_steps": 100,
    "stage": 1,
    "sps": 12.0,
    "recent_mean_raw_return": 9.5,
    "epsilon": 0.25,
}


def test_the_job_command_s_progress_is_silent_off_a_tty(
    capsys: pytest.CaptureFixture[str],
) -> None:
    bar = JobProgress()
    bar.show({})
    bar.show(PROGRESS)
    bar.show({**PROGRESS, "step": 100})
    bar.write("cancelling")
    bar.close()
    captured = capsys.readouterr()
    assert captured.err == ""
    assert captured.out == "cancelling\n"


def test_the_job_command_s_progress_is_a_tqdm_bar_on_a_tty(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    err = FakeTTY()
    monkeypatch.setattr("sys.stderr", err)
    bar = JobProgress()
    bar.show(PROGRESS)
    bar.show({**PROGRESS, "step": 70, "total_steps": 200, "stage": 2})
    bar.close()
    last = err.getvalue().rsplit("\r", 1)[-1]
    assert "70/200 steps" in last
    assert "stage 2" in last and "12 sps" in last and "return 9.5" in last
    assert "eps 0.250" in last


CONFIG = {
    "lr": 1e-4,
    "double_dqn": True,
    "hidden_sizes": [64, 64],
    "reward_spec": None,
    "replay": {"buffer_size": 1000, "prioritized": {"alpha": 0.6}},
}
FLAT = {
    "lr": 1e-4,
    "double_dqn": True,
    "hidden_sizes": "[64, 64]",
    "reward_spec": "None",
    "replay.buffer_size": 1000,
    "replay.prioritized.alpha": 0.6,
}


def test_hparams_are_flattened_to_scalars_and_strings() -> None:
    assert flatten_hparams(CONFIG) == FLAT


def _block_tensorboard(monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def blocked(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.startswith(("torch.utils.tensorboard", "tensorboard")):
            raise ImportError(f"blocked: {name}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", blocked)


def test_hparams_without_tensorboard_go_to_hparams_json(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    _block_tensorboard(monkeypatch)
    logger = MetricsLogger(tmp_path)
    logger.log(10, {"rollout/ep_rew_mean": 1.0})
    logger.hparams(CONFIG, {"eval/mean_reward": 20.0, "nan": float("nan"), "none": None})
    logger.close()
    assert not (tmp_path / "tensorboard").exists()
    written = json.loads((tmp_path / HPARAMS_FILE).read_text())
    assert written == {"hparams": FLAT, "metrics": {"eval/mean_reward": 20.0}}
    assert list(read_metrics(tmp_path)) == [{"step": 10, "rollout/ep_rew_mean": 1.0}]
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_hparams_with_tensorboard_reach_its_hparams_plugin(tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = MetricsLogger(tmp_path)
    logger.hparams(CONFIG, {"eval/mean_reward": 20.0})
    logger.close()
    assert json.loads((tmp_path / HPARAMS_FILE).read_text())["hparams"] == FLAT
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    plugins = events.PluginTagToContent("hparams")
    assert "_hparams_/experiment" in plugins and "_hparams_/session_start_info" in plugins
    from tensorboard.plugins.hparams import plugin_data_pb2

    start = plugin_data_pb2.HParamsPluginData.FromString(
        plugins["_hparams_/session_start_info"]
    ).session_start_info
    assert start.hparams["replay.buffer_size"].number_value == 1000
    assert start.hparams["hidden_sizes"].string_value == "[64, 64]"
    assert start.hparams["double_dqn"].number_value == 1  # torch writes a bool as a number
    assert "eval/mean_reward" in events.Tags()["scalars"]


def test_the_run_log_writes_the_hparams_of_a_run(tmp_path: Path) -> None:
    dqn = DQN(config=load_config(TINY), env=EnvSpec("CartPole-v1"), seed=0, run_dir=tmp_path)
    dqn.log.hparams(dqn.config.model_dump(mode="json"), {"eval/mean_reward": 9.0})
    dqn.log.close()
    written = json.loads((tmp_path / HPARAMS_FILE).read_text())
    assert written["metrics"] == {"eval/mean_reward": 9.0}
    assert all(isinstance(v, int | float | str | bool) for v in written["hparams"].values())
    assert written["hparams"]["network.hidden_sizes"] == "[16]"
    assert written["hparams"]["replay.buffer_size"] == 1000


def test_learn_records_its_hyperparameters_beside_what_they_scored(tmp_path: Path) -> None:
    dqn = DQN(config=load_config(TINY), env=EnvSpec("CartPole-v1"), seed=0, run_dir=tmp_path)
    dqn.learn(300)
    dqn.close()
    written = json.loads((tmp_path / HPARAMS_FILE).read_text())
    assert written["hparams"]["replay.buffer_size"] == 1000
    assert set(written["metrics"]) <= {"recent_mean_raw_return", "eval_mean"}
    assert written["metrics"]["recent_mean_raw_return"] > 0  # CartPole episodes ended in 300
