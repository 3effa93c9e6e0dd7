"""The layout of a checkpoint directory, and of a run's periodic checkpoints (§5.4).

Written by the executor (``DQN.save``, ``write_checkpoint``) and the curriculum runner, read by
the model registry and the service: the names live here so that every writer and reader agree.
"""

MODEL_FILE = "model.safetensors"  # the acting network's weights (float32)
META_FILE = "meta.json"  # CheckpointMeta
STATE_FILE = "state.safetensors"  # for resume: target network, optimizer tensors, torch RNG
STATE_META_FILE = "state.json"  # for resume: counters, optimizer hyper-parameters, numpy RNG
REPLAY_FILE = "replay.npz"  # for resume: the replay (numpy, `allow_pickle=False`)

CHECKPOINTS_DIR = "checkpoints"  # periodic checkpoints of a run, one `step_dir_name` each
STEP_DIR_GLOB = "step-*"
BEST_DIR = "best"  # a run's best-evaluated model so far: weights + meta, no resume state


def step_dir_name(step: int) -> str:
    """``step-0000012345``: zero-padded, so that the names sort by step."""
    return f"step-{step:010d}"
