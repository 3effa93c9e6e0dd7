"""Video Pinball end to end on a small budget, with the preset the shipped executor was trained
with (value rescaling, a lost ball ending the return, no nudge actions): frames replay, bf16 CNN
updates, metrics, checkpoints, evaluation on raw score, and a checkpoint round trip with
identical actions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hybrid_agent.envs import EnvSpec
from hybrid_agent.executor import DQN, FrameReplayBuffer, load_config, load_executor
from hybrid_agent.executor.metrics import read_metrics

STEPS = 2000
LEARNING_STARTS = 500


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[DQN, Path]:
    run_dir = tmp_path_factory.mktemp("vp-run")
    config = load_config(
        {
            "preset": "videopinball",
            "buffer_size": 3000,
            "learning_starts": LEARNING_STARTS,
            "exploration_steps": 1000,
            "target_update_interval": 500,
            "log_every": 250,
            "checkpoint_every": 1000,
            "eval_every": 0,
        }
    )
    # Short episodes, so that several end within the budget and rollout/* means exist.
    env = EnvSpec("ALE/VideoPinball-v5", {"max_episode_steps": 400, "nudge": 0})
    dqn = DQN(config=config, env=env, seed=0, run_dir=run_dir)
    dqn.learn(STEPS)
    return dqn, run_dir


def test_updates_are_finite_and_logged(run: tuple[DQN, Path]) -> None:
    dqn, run_dir = run
    records = list(read_metrics(run_dir))
    trained = [r for r in records if "train/loss" in r]
    assert len(trained) >= 5
    for record in trained:
        assert math.isfinite(record["train/loss"]) and math.isfinite(record["train/q_mean"])
        assert math.isfinite(record["train/grad_norm"])
    expected_updates = (STEPS - LEARNING_STARTS) // dqn.config.schedule.train_freq
    assert dqn.update.n_updates == expected_updates
    assert records[-1]["train/n_updates"] == expected_updates
    assert records[-1]["time/total_timesteps"] == STEPS
    assert records[-1]["rollout/exploration_rate"] == pytest.approx(
        dqn.config.exploration.exploration_final_eps
    )
    # Raw game score and shaped reward are reported apart (the preset shapes nothing).
    last = records[-1]
    assert last["rollout/ep_shaped_rew_mean"] == last["rollout/ep_rew_mean"]
    assert dqn.config.optimisation.value_rescale and dqn.config.optimisation.terminal_on_life_loss
    assert (run_dir / "tensorboard").is_dir()


def test_frames_are_stored_once(run: tuple[DQN, Path]) -> None:
    dqn, _ = run
    assert isinstance(dqn.replay, FrameReplayBuffer)
    # One 84x84 frame per transition (+ small per-transition arrays), not 2 x 4 frames.
    assert dqn.replay.nbytes / dqn.replay.capacity < 84 * 84 * 1.1


def test_periodic_checkpoints_keep_resume_state_only_in_the_newest(run: tuple[DQN, Path]) -> None:
    _, run_dir = run
    first, second = sorted((run_dir / "checkpoints").iterdir())
    assert first.name == "step-0000001000" and second.name == "step-0000002000"
    assert not (first / "state.json").exists() and (second / "state.json").is_file()
    assert (second / "replay.npz").is_file()
    resumed = DQN.load(second, resume=True)
    assert resumed.num_timesteps == STEPS and len(resumed.replay) == len(run[0].replay)


def test_checkpoint_round_trip_gives_identical_actions(
    run: tuple[DQN, Path], tmp_path: Path
) -> None:
    dqn, _ = run
    executor, meta = load_executor(dqn.save(tmp_path / "model"))
    assert meta.env_id == "ALE/VideoPinball-v5" and meta.observation.dtype == "uint8"
    assert meta.action_names == dqn.action_names and len(meta.action_names) == 6  # no nudges
    assert meta.env_overrides["nudge"] == 0
    assert meta.reward_spec is None or meta.reward_spec.terms == []
    obs = dqn.replay.sample(16).obs
    for o in obs:
        mine, theirs = dqn.executor.act(o), executor.act(o)
        np.testing.assert_array_equal(mine.q_values, theirs.q_values)
        assert mine.action == theirs.action


def test_evaluation_reports_raw_scores(run: tuple[DQN, Path]) -> None:
    dqn, _ = run
    returns = dqn.evaluate(2)
    assert len(returns) == 2
    # Raw pinball score: never negative.
    assert all(r >= 0 for r in returns)
    assert dqn.evaluate(2) == returns  # same seeds, own RNG: repeatable
