"""Checkpoints that are safe to load: safetensors weights + JSON metadata, never pickle.

A checkpoint is a directory (docs/ARCHITECTURE.md, rule 6):

    model.safetensors   the acting network's weights (float32)
    meta.json           CheckpointMeta: format version, env id, config (grouped; older ones
                        flat), spaces, action names ...
    state.safetensors   optional, for resume: target network, optimizer tensors, torch RNG
    state.json          optional, for resume: counters, optimizer hyper-parameters, numpy RNG
    replay.npz          optional, for resume: the replay (numpy, `allow_pickle=False`)

Loading validates `format_version`, the metadata (pydantic, unknown fields rejected), then the
tensor names, shapes and dtypes against the network the metadata describes. Tensors are
written from the CPU and read onto it, so a checkpoint is device-free (`load_network`'s
``device`` says where the network goes). safetensors parses a JSON header and raw bytes only,
so a pickle or a torch zip file in its place is an error, not code.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import safetensors
import safetensors.torch
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hybrid_agent import __version__
from hybrid_agent.contracts import RewardSpec
from hybrid_agent.contracts.checkpoint import (
    CHECKPOINTS_DIR,
    META_FILE,
    MODEL_FILE,
    STATE_META_FILE,
    STEP_DIR_GLOB,
)
from hybrid_agent.executor.config import SAVED_CONTEXT, DQNConfig
from hybrid_agent.executor.device import resolve_device
from hybrid_agent.executor.executor import Executor
from hybrid_agent.executor.networks import QNetwork, build_q_network

FORMAT_VERSION = 1
_MAX_JSON_BYTES = 4_000_000  # meta/state JSON is a few KB; refuse to parse anything huge

PathLike = str | os.PathLike[str]


class CheckpointError(ValueError):
    """A checkpoint that is missing, malformed, of another format version or does not fit."""


class ObservationSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    shape: list[Annotated[int, Field(ge=1, le=100_000)]] = Field(min_length=1, max_length=4)
    dtype: Literal["uint8", "float32"]


class CheckpointMeta(BaseModel):
    """`meta.json`: everything needed to rebuild and use the network, and where it came from."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: Literal[1]
    env_id: str = Field(max_length=200)
    config: DQNConfig
    observation: ObservationSpec
    n_actions: int = Field(ge=1, le=1024)
    action_names: list[Annotated[str, Field(min_length=1, max_length=64)]]
    steps_trained: int = Field(0, ge=0)
    metrics: dict[str, float] = Field(default_factory=dict, max_length=256)
    reward_spec: RewardSpec | None = None
    env_overrides: dict[str, bool | int | float | str] = Field(default_factory=dict)
    guided_by: str | None = Field(
        None,
        max_length=64,
        description="The planner (`Planner.name`) whose strategy rules the guide margin taught "
        "this executor; planners are told (`PlanningContext.executor_guided_by`).",
    )
    lineage: dict[str, Annotated[str, Field(max_length=1000)]] = Field(
        default_factory=dict,
        max_length=32,
        description="Where the weights came from (run, command, checkpoint, machine), as text.",
    )
    created_at: str = Field("", max_length=64)
    hybrid_agent_version: str = Field("", max_length=64)

    @model_validator(mode="after")
    def _names_fit(self) -> CheckpointMeta:
        if len(self.action_names) != self.n_actions:
            raise ValueError(
                f"action_names has {len(self.action_names)} names for n_actions={self.n_actions}"
            )
        return self


def make_meta(
    *,
    env_id: str,
    config: DQNConfig,
    network: QNetwork,
    obs_dtype: str,
    action_names: list[str],
    steps_trained: int,
    metrics: Mapping[str, float] | None = None,
    reward_spec: RewardSpec | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    guided_by: str | None = None,
) -> CheckpointMeta:
    return CheckpointMeta(
        format_version=FORMAT_VERSION,
        env_id=env_id,
        config=config,
        observation=ObservationSpec(shape=list(network.obs_shape), dtype=obs_dtype),
        n_actions=network.n_actions,
        action_names=action_names,
        steps_trained=steps_trained,
        metrics=dict(metrics or {}),
        reward_spec=reward_spec,
        env_overrides=dict(env_overrides or {}),
        guided_by=guided_by,
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
        hybrid_agent_version=__version__,
    )


# --------------------------------------------------------------------------- writing


def write_checkpoint(
    path: PathLike, meta: CheckpointMeta, network: torch.nn.Module, extra: Callable[[Path], None]
) -> Path:
    """Write a checkpoint directory atomically: build it aside, then swap it into place.

    `extra(tmp_dir)` writes the optional resume files into the directory being built.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    building = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.building-"))
    try:
        save_tensors(building / MODEL_FILE, network.state_dict())
        write_json(building / META_FILE, meta.model_dump(mode="json"))
        extra(building)
        # mkdtemp and safetensors create owner-only entries; a checkpoint is meant to be shared.
        for file in building.iterdir():
            file.chmod(0o644)
        building.chmod(0o755)
        if target.exists():
            retired = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
            os.replace(target, retired / "checkpoint")
            os.replace(building, target)
            shutil.rmtree(retired)
        else:
            os.replace(building, target)
    except BaseException:
        shutil.rmtree(building, ignore_errors=True)
        raise
    return target


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
    # safetensors wants contiguous, unshared storage; channels_last weights are neither. On the
    # CPU first (a no-op there): a checkpoint is device-free, whatever device trained it.
    safetensors.torch.save_file(
        {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}, path
    )


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


# --------------------------------------------------------------------------- reading


def read_json(path: Path) -> Any:
    """Parse a JSON file of a checkpoint (bounded size), with errors naming the file."""
    try:
        size = path.stat().st_size
    except OSError:
        raise CheckpointError(f"{path}: missing") from None
    if size > _MAX_JSON_BYTES:
        raise CheckpointError(f"{path}: {size} bytes, larger than any checkpoint JSON")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f"{path}: not valid JSON ({error})") from None


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Read a safetensors file; anything else (a pickle, a torch zip) is an error, not code."""
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        return safetensors.torch.load_file(path, device="cpu")  # callers copy to their device
    except (safetensors.SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{path}: not a valid safetensors file ({error})") from None


def read_meta(path: PathLike) -> CheckpointMeta:
    """Validate `meta.json` of checkpoint directory `path`."""
    file = Path(path) / META_FILE
    data = read_json(file)
    if not isinstance(data, dict):
        raise CheckpointError(f"{file}: expected a JSON object")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{file}: format_version {version!r} is not supported "
            f"(this code reads {FORMAT_VERSION})"
        )
    try:
        # A saved config reads in any spelling its version wrote (flat before the groups), and
        # drops the options removed since (config.REMOVED): the checkpoint loads as trained.
        return CheckpointMeta.model_validate(data, context=SAVED_CONTEXT)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'meta'}: {e['msg']}" for e in error.errors()
        )
        raise CheckpointError(f"{file}: invalid metadata: {problems}") from None


def load_weights(
    module: torch.nn.Module, tensors: Mapping[str, torch.Tensor], source: Path
) -> None:
    """Copy `tensors` into `module`, requiring exactly its names, shapes and float32 dtype."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(f"{source}: tensors missing {missing}, unexpected {unexpected}")
    for name, tensor in tensors.items():
        want = expected[name]
        if tensor.shape != want.shape or tensor.dtype != want.dtype:
            raise CheckpointError(
                f"{source}: tensor {name!r} is {tuple(tensor.shape)} {tensor.dtype}, "
                f"the network needs {tuple(want.shape)} {want.dtype}"
            )
    module.load_state_dict(tensors, strict=True)


def load_network(
    path: PathLike, meta: CheckpointMeta | None = None, *, device: str | torch.device = "auto"
) -> QNetwork:
    """The acting network of checkpoint `path`, in eval mode, on ``device`` (`resolve_device`:
    "auto" is CUDA device 0 when there is one, else the CPU)."""
    where = resolve_device(device)  # before reading anything: a bad device is the error
    meta = meta or read_meta(path)
    # Built for the device (which decides bf16 "auto"); the weights are read onto the CPU and
    # copied onto it.
    network = build_q_network(meta.config, meta.observation.shape, meta.n_actions, device=where)
    load_weights(network, load_tensors(Path(path) / MODEL_FILE), Path(path) / MODEL_FILE)
    return network.eval()


def load_executor(
    path: PathLike, *, seed: int = 0, beta: float = 1.0, device: str | torch.device = "auto"
) -> tuple[Executor, CheckpointMeta]:
    """An `Executor` acting with checkpoint `path` as its default skill (its network on
    ``device``), and its metadata."""
    meta = read_meta(path)
    network = load_network(path, meta, device=device)
    executor = Executor(
        networks={"default": network},
        action_names=meta.action_names,
        beta=beta,
        seed=seed,
    )
    return executor, meta


# --------------------------------------------------------------------------- resume state


def latest_checkpoint(run_dir: PathLike) -> Path | None:
    """The newest periodic checkpoint that can resume a run, if any."""
    candidates = sorted((Path(run_dir) / CHECKPOINTS_DIR).glob(STEP_DIR_GLOB))
    resumable = [c for c in candidates if (c / STATE_META_FILE).is_file()]
    return resumable[-1] if resumable else None


class TrainState(BaseModel):
    """`state.json`: what resuming needs besides tensors (validated, unknown fields rejected)."""

    model_config = ConfigDict(extra="forbid")

    state_version: Literal[1] = 1
    seed: int
    num_timesteps: int = Field(ge=0)
    episodes: int = Field(ge=0)
    n_updates: int = Field(ge=0)
    exploration_steps: int | None = Field(ge=0)
    epsilon_floor: float | None = Field(ge=0.0, le=1.0)
    target_block: int = Field(ge=0)
    base_env_overrides: dict[str, bool | int | float | str]
    base_reward_spec: RewardSpec | None
    recent_episodes: list[tuple[float, float, int]] = Field(max_length=1000)
    last_eval_returns: list[float] | None
    optimizer_param_groups: list[dict[str, Any]] = Field(max_length=16)
    acting_rng: dict[str, Any]
    best_eval: tuple[int, float] | None = None  # (step, mean) of run_dir/best/; older: none
    # Where prioritized replay's beta reaches 1 (DQN.priority_horizon); written only when set,
    # so a run with uniform replay writes the state it always wrote.
    priority_horizon: int | None = Field(None, ge=1)

    @classmethod
    def read(cls, path: Path) -> TrainState:
        data = read_json(path)
        try:
            return cls.model_validate(data)
        except ValidationError as error:
            raise CheckpointError(f"{path}: invalid resume state: {error}") from None
