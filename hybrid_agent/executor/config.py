"""`DQNConfig`: every knob of the executor's training, bounded and described; presets; loading.

Field names follow Stable-Baselines3 where SB3 has the same knob (`learning_rate`,
`buffer_size`, `train_freq`, `target_update_interval`, `exploration_final_eps` ...), so a
config reads the same to anyone who knows SB3 and the benchmarks can map one onto the other.
"""

from __future__ import annotations

import difflib
import json
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hybrid_agent.contracts import EnvFamily, RewardSpec

NetworkKind = Literal["mlp", "nature_cnn"]


class ConfigError(ValueError):
    """A config that does not validate; the message names every offending field."""


class DQNConfig(BaseModel):
    """Network, replay, update, exploration, evaluation and speed settings of one DQN run."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # -- network
    network: NetworkKind = Field(
        "mlp", description="`mlp` for vector observations, `nature_cnn` for (4, 84, 84) frames."
    )
    hidden_sizes: list[Annotated[int, Field(ge=1, le=8192)]] = Field(
        default_factory=lambda: [256, 256],
        min_length=1,
        max_length=4,
        description="Fully connected layers after the torso (after the convolutions for CNNs).",
    )
    dueling: bool = Field(False, description="Separate value and advantage heads.")

    # -- replay and targets
    buffer_size: int = Field(100_000, ge=1, le=10_000_000, description="Replay capacity.")
    batch_size: int = Field(32, ge=1, le=4096, description="Transitions per gradient step.")
    gamma: float = Field(0.99, ge=0.0, le=1.0, description="Discount factor.")
    n_step: int = Field(1, ge=1, le=20, description="Steps of reward summed per target.")
    double_dqn: bool = Field(True, description="Online net picks the next action, target rates it.")

    # -- optimisation
    optimizer: Literal["adam", "rmsprop"] = Field("adam", description="Optimizer.")
    learning_rate: float = Field(1e-4, gt=0.0, le=1.0, description="Optimizer step size.")
    optimizer_eps: float = Field(
        1e-8, gt=0.0, le=1.0, description="Denominator epsilon of Adam / RMSprop."
    )
    rmsprop_alpha: float = Field(
        0.99, gt=0.0, lt=1.0, description="RMSprop smoothing constant (ignored by Adam)."
    )
    loss: Literal["huber", "mse"] = Field("huber", description="Huber = smooth L1 (delta 1).")
    reward_clip: float | None = Field(
        None,
        gt=0.0,
        le=1e6,
        description="Clip each step's training reward to [-c, c] (Nature DQN: 1); null = none. "
        "Reported scores stay the raw game score.",
    )
    reward_scale: float = Field(
        1.0, gt=0.0, le=1e6, description="Multiply each step's training reward (after clipping)."
    )
    value_rescale: bool = Field(
        False,
        description="Learn h(Q), h(x) = sign(x)(sqrt(|x|+1) - 1) + eps*x (Pohlen et al. 2018): "
        "targets h(R + gamma^n h^-1(Q_target)); fits unclipped rewards of any scale.",
    )
    value_rescale_eps: float = Field(
        1e-3, gt=0.0, le=1.0, description="The eps of the value rescaling h."
    )
    guide_margin: float = Field(
        0.0,
        ge=0.0,
        le=100.0,
        description="Large-margin loss of DQfD (Hester et al. 2018) towards the action a "
        "strategy rule chose, on the training states where one held (needs a strategist in "
        "`learn`): `max_a [Q(s,a) + m*(a != g)] - Q(s,g)`. Distils the planner's rules into "
        "the executor, in the network's value space (h-space with value_rescale). 0 = off.",
    )
    guide_weight: float = Field(
        1.0, gt=0.0, le=100.0, description="Weight of the guide margin loss (DQfD's lambda_2)."
    )
    train_lookahead: bool = Field(
        False,
        description="Apply the strategies' `lookahead` to training actions too (needs a "
        "strategist in `learn` and an Atari env): an action the copy of the game replaces is "
        "the one taken and stored, and the guide margin teaches it as a rule's action. Jobs "
        "refuse it without those; `learn` warns.",
    )
    train_lookahead_losses: bool = Field(
        False,
        description="With `train_lookahead`: also store every try of the copy that lost a life "
        "as a short episode in the replay, from the checked step to the lost life (terminal "
        "there with `terminal_on_life_loss`), so the executor learns the drains its own games "
        "show only a few times each. Needs unshaped rewards (the copy has no shaping).",
    )
    terminal_on_life_loss: bool = Field(
        False,
        description="A lost life ends the bootstrapped return in the replay (the env plays on): "
        "losing a ball costs its whole future value, at the value's own scale.",
    )
    max_grad_norm: float | None = Field(
        10.0, gt=0.0, le=1e6, description="Clip the global gradient norm; null = no clipping."
    )
    learning_starts: int = Field(
        1000, ge=0, le=10_000_000, description="Env steps collected before the first update."
    )
    train_freq: int = Field(4, ge=1, le=100_000, description="Env steps between update rounds.")
    gradient_steps: int = Field(1, ge=1, le=10_000, description="Gradient steps per round.")
    target_update_interval: int = Field(
        1000, ge=1, le=10_000_000, description="Env steps between target-network updates."
    )
    tau: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="Target update `target = tau*online + (1-tau)*target`; 1 = hard copy.",
    )

    # -- exploration
    exploration: Literal["epsilon", "boltzmann"] = Field(
        "epsilon", description="Epsilon-greedy or Boltzmann (softmax over Q / temperature)."
    )
    exploration_initial_eps: float = Field(1.0, ge=0.0, le=1.0, description="Epsilon at step 0.")
    exploration_final_eps: float = Field(0.05, ge=0.0, le=1.0, description="Epsilon at the end.")
    exploration_steps: int | None = Field(
        None,
        ge=0,
        le=100_000_000,
        description="Env steps of the linear decay; null = `exploration_fraction` of the "
        "first `learn` call's steps.",
    )
    exploration_fraction: float = Field(
        0.1, gt=0.0, le=1.0, description="Used when `exploration_steps` is null."
    )
    boltzmann_initial_tau: float = Field(
        1.0, gt=0.0, le=1e6, description="Boltzmann temperature at step 0."
    )
    boltzmann_final_tau: float = Field(
        0.01, gt=0.0, le=1e6, description="Boltzmann temperature after the decay."
    )

    # -- evaluation, checkpoints, logging
    eval_every: int = Field(
        0, ge=0, le=100_000_000, description="Env steps between evaluations; 0 = never."
    )
    eval_episodes: int = Field(10, ge=1, le=1000, description="Episodes per evaluation.")
    eval_epsilon: float | None = Field(
        None, ge=0.0, le=1.0, description="Epsilon while evaluating; null = 0.05 Atari, 0 else."
    )
    checkpoint_every: int = Field(
        0, ge=0, le=100_000_000, description="Env steps between checkpoints; 0 = never."
    )
    checkpoint_replay: bool = Field(
        True, description="Checkpoints include the replay (`replay.npz`) for an exact resume."
    )
    log_every: int = Field(1000, ge=1, le=10_000_000, description="Env steps between metrics.")

    # -- speed
    torch_threads: int | None = Field(
        None, ge=1, le=256, description="torch intra-op threads; null = leave torch's setting."
    )
    bf16: bool | Literal["auto"] = Field(
        False,
        description="bfloat16 autocast for the convolutions (heads and loss stay fp32). "
        '"auto": on when the CPU computes bfloat16 natively (AVX-512 BF16 or AMX); elsewhere '
        "oneDNN emulates it, measured 6x slower per update on an AVX2-only CPU.",
    )
    channels_last: bool = Field(False, description="channels_last memory format for the CNN.")

    # -- reward shaping applied to the training env (raw game return is reported separately)
    reward_spec: RewardSpec | None = Field(
        None, description="Default shaping of this config; `DQN(reward_spec=...)` replaces it."
    )

    @model_validator(mode="after")
    def _consistent(self) -> DQNConfig:
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size ({self.batch_size}) must not exceed buffer_size ({self.buffer_size})"
            )
        if self.train_lookahead_losses and not self.train_lookahead:
            raise ValueError("train_lookahead_losses needs train_lookahead (it keeps its tries)")
        if self.train_lookahead_losses and self.reward_spec is not None:
            raise ValueError("train_lookahead_losses needs unshaped rewards: the copy has none")
        return self

    def exploration_horizon(self, total_steps: int) -> int:
        """Length of the exploration decay in env steps, for a first `learn(total_steps)`."""
        if self.exploration_steps is not None:
            return self.exploration_steps
        return max(1, round(self.exploration_fraction * total_steps))


# --------------------------------------------------------------------------- presets

# The values live in presets.toml (package data), one table per preset plus an env-id table;
# see the file's header for the layout and each preset's comment for why it is what it is.
PRESETS_FILE = "presets.toml"
EnvOverrideValue = bool | int | float | str
_PRESET_KEYS = {"env_id", "env_overrides", "config"}


@dataclass(frozen=True)
class Preset:
    """One entry of the presets file: a config, the env it was tuned on, its env overrides."""

    name: str
    config: DQNConfig
    env_id: str
    env_overrides: Mapping[str, EnvOverrideValue]


@dataclass(frozen=True)
class PresetFile:
    """The parsed presets file: presets by name, and the preset each env id trains with."""

    presets: Mapping[str, Preset]
    env: Mapping[str, str]


def load_presets(path: str | os.PathLike[str] | None = None) -> PresetFile:
    """Parse and validate a presets file (default: the shipped ``presets.toml``).

    Raises `ConfigError` naming the file, the preset and the field of the first problem.
    """
    if path is None:
        source = f"hybrid_agent/executor/{PRESETS_FILE}"
        # importlib.resources, not __file__: package data read the same from a wheel or a zip.
        shipped = resources.files("hybrid_agent.executor").joinpath(PRESETS_FILE)
        return parse_presets(shipped.read_text(encoding="utf-8"), source=source)
    try:
        content = Path(path).read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"presets file {path}: {error.strerror}") from None
    return parse_presets(content, source=str(path))


def parse_presets(text: str, *, source: str = PRESETS_FILE) -> PresetFile:
    """A `PresetFile` from TOML text; ``source`` names it in error messages."""

    def fail(message: str) -> ConfigError:
        return ConfigError(f"presets file {source}: {message}")

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise fail(f"not valid TOML: {error}") from None
    unknown = sorted(set(data) - {"env", "presets"})
    if unknown:
        raise fail(f"unknown top-level key(s) {unknown}; expected [env] and [presets.NAME]")
    tables = data.get("presets", {})
    if not isinstance(tables, dict) or not tables:
        raise fail("[presets.NAME]: no presets defined")
    presets = {name: _parse_preset(name, table, fail) for name, table in tables.items()}
    env = data.get("env", {})
    if not isinstance(env, dict):
        raise fail("[env] must be a table of env id = preset name")
    for env_id, name in env.items():
        if name not in presets:
            raise fail(f"env {env_id!r}: unknown preset {name!r}; presets: {sorted(presets)}")
    return PresetFile(presets=MappingProxyType(presets), env=MappingProxyType(dict(env)))


def _parse_preset(name: str, table: Any, fail: Callable[[str], ConfigError]) -> Preset:
    where = f"preset {name!r}"
    if not isinstance(table, dict):
        raise fail(f"{where}: must be a table [presets.{name}]")
    unknown = sorted(set(table) - _PRESET_KEYS)
    if unknown:
        raise fail(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_PRESET_KEYS)}")
    env_id = table.get("env_id")
    if not isinstance(env_id, str) or not env_id:
        raise fail(f"{where}: env_id: the env id it was tuned on is required (a string)")
    overrides = table.get("env_overrides", {})
    if not isinstance(overrides, dict) or not all(
        isinstance(v, bool | int | float | str) for v in overrides.values()
    ):
        raise fail(f"{where}: env_overrides: must be a table of names = numbers or strings")
    values = table.get("config")
    if not isinstance(values, dict):
        raise fail(f"{where}: config: a [presets.{name}.config] table of DQNConfig fields")
    try:
        config = DQNConfig.model_validate(values)
    except ValidationError as error:
        # _readable names each field: "preset 'x': invalid DQN config: learning_rate: ..."
        raise fail(f"{where}: {_readable(error)}") from None
    return Preset(name, config, env_id, MappingProxyType(dict(overrides)))


SHIPPED_PRESETS = load_presets()  # at import: a bad shipped file fails loudly and early
# The views callers have used since the presets were Python constants.
PRESETS: dict[str, DQNConfig] = {n: p.config for n, p in SHIPPED_PRESETS.presets.items()}
PRESET_ENVS: dict[str, str] = {n: p.env_id for n, p in SHIPPED_PRESETS.presets.items()}
# Env overrides a preset is meant to be trained with on its env (they change the action space).
PRESET_ENV_OVERRIDES: dict[str, dict[str, EnvOverrideValue]] = {
    n: dict(p.env_overrides) for n, p in SHIPPED_PRESETS.presets.items() if p.env_overrides
}


def preset_for(family: EnvFamily) -> Literal["cartpole", "videopinball"]:
    """The preset an env family trains with when none is named: its own env's recipe."""
    return "videopinball" if family == "atari" else "cartpole"


def preset_for_env(env_id: str) -> str:
    """The preset the presets file's ``[env]`` table gives ``env_id``, e.g. ``videopinball``.

    Raises `ConfigError` for an env id the table lacks, listing the ones it has.
    """
    try:
        return SHIPPED_PRESETS.env[env_id]
    except KeyError:
        raise ConfigError(
            f"preset: no preset for env {env_id!r} in {PRESETS_FILE}; it has presets for "
            f"{sorted(SHIPPED_PRESETS.env)}; name one of {sorted(PRESETS)} instead"
        ) from None


def get_preset(name: str) -> DQNConfig:
    """The named preset (`cartpole`, `videopinball`); its env id is `PRESET_ENVS[name]`.

    The preset's reward shaping, if any, is its `reward_spec` field.
    """
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(
            f"preset: unknown preset {name!r}; choose from {sorted(PRESETS)}"
        ) from None


# --------------------------------------------------------------------------- loading

ConfigSource = str | os.PathLike[str] | Mapping[str, Any] | DQNConfig


def load_config(source: ConfigSource, /, **overrides: Any) -> DQNConfig:
    """Build a `DQNConfig` from a JSON/TOML file, a mapping or a config, plus overrides.

    A mapping (or file) may name a `"preset"` to start from; its other keys replace the
    preset's values, and `overrides` replace those. Raises `ConfigError` naming each unknown
    or out-of-range field.
    """
    if isinstance(source, DQNConfig):
        values: dict[str, Any] = source.model_dump()
    elif isinstance(source, Mapping):
        values = dict(source)
    else:
        values = read_config_file(Path(source))
    preset = values.pop("preset", None)
    if preset is not None:
        values = {**get_preset(str(preset)).model_dump(), **values}
    values.update(overrides)
    try:
        return DQNConfig.model_validate(values)
    except ValidationError as error:
        raise ConfigError(_readable(error)) from None


def parse_assignments(assignments: list[str]) -> dict[str, Any]:
    """`["lr=1e-3", "hidden_sizes=[64,64]"]` -> dict; values are JSON where they parse."""
    out: dict[str, Any] = {}
    for item in assignments:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected key=value")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw  # a bare word such as `rmsprop`
    return out


def read_config_file(path: Path) -> dict[str, Any]:
    """The table of a JSON or TOML config file (not validated yet)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"config file {path}: {error.strerror}") from None
    try:
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as error:
        kind = "TOML" if path.suffix == ".toml" else "JSON"
        raise ConfigError(f"config file {path}: not valid {kind}: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a table/object")
    return data


def _readable(error: ValidationError) -> str:
    """One line per problem, each starting with the dotted field name."""
    known = list(DQNConfig.model_fields)
    lines = []
    for problem in error.errors():
        loc = problem["loc"]
        field = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in loc).replace(".[", "[")
        if problem["type"] == "extra_forbidden":
            close = difflib.get_close_matches(str(loc[-1]), known, n=1) if len(loc) == 1 else []
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            lines.append(f"{field}: unknown field{hint}")
        else:
            given = problem.get("input")
            shown = "" if isinstance(given, dict) else f" (got {given!r})"
            lines.append(f"{field or 'config'}: {problem['msg']}{shown}")
    return "invalid DQN config: " + "; ".join(lines)


def bf16_enabled(config: DQNConfig) -> bool:
    """Whether `config.bf16` turns bfloat16 on here ("auto": when the CPU has native bf16)."""
    if config.bf16 != "auto":
        return bool(config.bf16)
    import torch

    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
