"""Checkpoints: exact round trips, exact resume state, and loading never runs code."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_agent.contracts.checkpoint import MODEL_FILE, STATE_FILE, STATE_META_FILE
from hybrid_agent.envs import EnvSpec
from hybrid_agent.executor import (
    DQN,
    CheckpointError,
    load_config,
    load_executor,
    read_meta,
)

# A tiny CartPole learner: learns from step 100, a few hundred updates in well under a second.
SMALL = load_config(
    {
        "preset": "cartpole",
        "hidden_sizes": [32, 32],
        "learning_starts": 100,
        "train_freq": 4,
        "gradient_steps": 1,
        "batch_size": 16,
        "buffer_size": 2000,
        "eval_every": 0,
    }
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[DQN, Path]:
    dqn = DQN(config=SMALL, env=EnvSpec("CartPole-v1"), seed=3)
    dqn.learn(600)
    path = dqn.save(tmp_path_factory.mktemp("ckpt") / "model", include_state=True)
    return dqn, path


def pickle_that_creates(target: Path) -> bytes:
    """A protocol-0 pickle that, if unpickled, calls open(target, 'w') and creates the file.

    Written by hand so the test never imports pickle.
    """
    return f"c__builtin__\nopen\n(V{target}\nVw\ntR.".encode()


def test_layout_and_metadata(trained: tuple[DQN, Path]) -> None:
    _, path = trained
    names = {p.name for p in path.iterdir()}
    assert {"model.safetensors", "meta.json", "state.safetensors", "state.json"} <= names
    assert "replay.npz" in names
    meta = read_meta(path)
    assert meta.format_version == 1 and meta.env_id == "CartPole-v1"
    assert meta.action_names == ["LEFT", "RIGHT"] and meta.n_actions == 2
    assert meta.observation.shape == [4] and meta.observation.dtype == "float32"
    assert meta.steps_trained == 600 and meta.config == SMALL


def test_round_trip_gives_identical_q_values_and_actions(trained: tuple[DQN, Path]) -> None:
    dqn, path = trained
    executor, _ = load_executor(path)
    obs = np.random.default_rng(0).standard_normal((50, 4)).astype(np.float32)
    for o in obs:
        mine, theirs = dqn.executor.act(o), executor.act(o)
        np.testing.assert_array_equal(mine.q_values, theirs.q_values)
        assert mine.action == theirs.action
    reloaded = DQN.load(path)
    assert reloaded.num_timesteps == 600
    assert [reloaded.predict(o)[0] for o in obs] == [dqn.predict(o)[0] for o in obs]
    batch, state = reloaded.predict(obs)  # SB3's (action, state): an array for a batch
    assert state is None and batch.tolist() == [dqn.predict(o)[0] for o in obs]


def test_resume_restores_optimizer_replay_and_rng_exactly(trained: tuple[DQN, Path]) -> None:
    dqn, path = trained
    resumed = DQN.load(path, resume=True)
    assert (resumed.num_timesteps, resumed.episodes) == (dqn.num_timesteps, dqn.episodes)
    assert resumed.update.n_updates == dqn.update.n_updates
    assert resumed.exploration_steps == dqn.exploration_steps
    assert len(resumed.replay) == len(dqn.replay)
    assert resumed.executor.rng_state == dqn.executor.rng_state
    # A copy of the original, to advance it without disturbing the shared fixture.
    original = DQN.load(path, resume=True)
    for model in (resumed, original):
        batch = model.replay.sample(SMALL.optimisation.batch_size)
        model.update.step(batch)
    for a, b in zip(resumed.q_net.parameters(), original.q_net.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    target_a = resumed.update.target.state_dict()
    target_b = dqn.update.target.state_dict()
    assert all(torch.equal(target_a[k], target_b[k]) for k in target_a)
    optim = resumed.update.optimizer.state_dict()["state"]
    assert set(optim) == set(dqn.update.optimizer.state_dict()["state"])


def test_resume_needs_state(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    _, path = trained
    bare = tmp_path / "bare"
    shutil.copytree(path, bare)
    (bare / STATE_META_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"state\.json: missing"):
        DQN.load(bare, resume=True)


def copy_of(path: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(path, target)
    return target


def test_pickle_as_weights_is_rejected_without_running(
    trained: tuple[DQN, Path], tmp_path: Path
) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    marker = tmp_path / "pwned"
    (bad / MODEL_FILE).write_bytes(pickle_that_creates(marker))
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_executor(bad)
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        DQN.load(bad)
    assert not marker.exists()


def test_torch_zip_as_weights_is_rejected(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    marker = tmp_path / "pwned-zip"
    with zipfile.ZipFile(bad / MODEL_FILE, "w") as archive:  # torch.save's container format
        archive.writestr("archive/data.pkl", pickle_that_creates(marker))
        archive.writestr("archive/version", "3\n")
    with pytest.raises(CheckpointError, match="not a valid safetensors file"):
        load_executor(bad)
    assert not marker.exists()


def test_pickle_as_resume_state_is_rejected(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    marker = tmp_path / "pwned-state"
    (bad / STATE_FILE).write_bytes(pickle_that_creates(marker))
    with pytest.raises(CheckpointError, match=r"state\.safetensors: not a valid safetensors file"):
        DQN.load(bad, resume=True)
    assert not marker.exists()


def test_pickled_replay_is_rejected(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    # An .npz whose array is an object array: loadable only with allow_pickle=True.
    with zipfile.ZipFile(bad / "replay.npz", "w") as archive:
        header = "{'descr': '|O', 'fortran_order': False, 'shape': (1,), }"
        npy = b"\x93NUMPY\x01\x00" + len(header + "\n").to_bytes(2, "little")
        archive.writestr("meta.npy", npy + (header + "\n").encode() + b"N.")
    with pytest.raises(ValueError, match="allow_pickle"):
        DQN.load(bad, resume=True)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format_version": 2}, "format_version 2 is not supported"),
        ({"surprise": True}, "surprise: Extra inputs are not permitted"),
        ({"n_actions": 3}, "action_names has 2 names for n_actions=3"),
        ({"config": {"network": "transformer"}}, "config.network"),
    ],
)
def test_crafted_metadata_is_rejected(
    trained: tuple[DQN, Path], tmp_path: Path, change: dict[str, object], message: str
) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    meta = json.loads((bad / "meta.json").read_text())
    for key, value in change.items():
        meta[key] = {**meta[key], **value} if isinstance(value, dict) else value
    (bad / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=message):
        load_executor(bad)


def test_weights_that_do_not_fit_the_metadata_are_rejected(
    trained: tuple[DQN, Path], tmp_path: Path
) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    meta = json.loads((bad / "meta.json").read_text())
    meta["config"]["network"]["hidden_sizes"] = [64, 32]
    (bad / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"tensor 'body\.0\.\w+' is \(32"):
        load_executor(bad)


def test_meta_json_that_is_not_json_is_rejected(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    _, path = trained
    bad = copy_of(path, tmp_path)
    (bad / "meta.json").write_bytes(b"\x80\x03cos\nsystem\n")
    with pytest.raises(CheckpointError, match=r"meta\.json: not valid JSON"):
        load_executor(bad)


def test_save_replaces_an_existing_checkpoint(trained: tuple[DQN, Path], tmp_path: Path) -> None:
    dqn, _ = trained
    target = tmp_path / "model"
    dqn.save(target, include_state=True)
    dqn.save(target)  # without state: the old state files must not linger
    assert {p.name for p in target.iterdir()} == {"model.safetensors", "meta.json"}
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
