"""Checks pydantic can't express: known env ids, optional video support, observations.

Each failure is a 422 problem naming the field, raised before anything is stored.
"""

from __future__ import annotations

import base64
import binascii
import functools
import importlib.util
from typing import Any

import gymnasium as gym
import numpy as np

from api.errors import unprocessable
from hybrid_agent.envs import env_family
from hybrid_agent.envs.families import register_ale

# The largest offset, seq or step index a query may name: inside SQLite's (and every SQL
# database's) 64-bit integers, so a bigger one is a 422 rather than an overflow in the driver.
MAX_INDEX = 2**62


@functools.cache
def _registered(env_id: str) -> bool:
    register_ale()
    return env_id in gym.registry


def check_env_id(env_id: str, field: str = "body.env_id") -> None:
    try:
        env_family(env_id)
    except ValueError as e:
        raise unprocessable(field, str(e), "unknown_env") from None
    if not _registered(env_id):
        raise unprocessable(
            field, f"unknown env id {env_id!r} (no such ALE game or version)", "unknown_env"
        )


def check_video_support(env_id: str, field: str = "body.record_video") -> None:
    """Atari renders through ALE; classic control renders with pygame (the [video] extra)."""
    if env_family(env_id) == "classic_control" and importlib.util.find_spec("pygame") is None:
        raise unprocessable(
            field,
            f"recording {env_id} needs pygame, which is not installed: "
            f"pip install 'hybrid-agent[video]' (Atari games record without it)",
            "missing_extra",
        )


def parse_observation(
    observation: Any,
    observation_b64: str | None,
    *,
    shape: tuple[int, ...],
    dtype: np.dtype[Any],
) -> np.ndarray:
    """One observation as an array of ``shape`` and ``dtype``, or a 422 naming the field.

    ``observation`` is (nested) JSON numbers; ``observation_b64`` is the raw C-order bytes in
    the model's dtype, base64-encoded (far cheaper for image stacks). Exactly one is given.
    """
    if (observation is None) == (observation_b64 is None):
        raise unprocessable(
            "body.observation", "give exactly one of `observation` and `observation_b64`"
        )
    if observation_b64 is not None:
        field = "body.observation_b64"
        try:
            raw = base64.b64decode(observation_b64, validate=True)
        except (binascii.Error, ValueError):
            raise unprocessable(field, "not valid base64") from None
        expected = int(np.prod(shape)) * dtype.itemsize
        if len(raw) != expected:
            raise unprocessable(
                field,
                f"decodes to {len(raw)} bytes; shape {list(shape)} of {dtype} needs {expected}",
                "wrong_shape",
            )
        array = np.frombuffer(raw, dtype=dtype).reshape(shape)
    else:
        field = "body.observation"
        try:
            values = np.asarray(observation, dtype=np.float64)
        except (ValueError, TypeError):
            raise unprocessable(
                field, "must be a (nested) list of numbers with a regular shape"
            ) from None
        if values.shape != shape:
            raise unprocessable(
                field, f"shape {list(values.shape)}; the model expects {list(shape)}", "wrong_shape"
            )
        if not np.isfinite(values).all():
            raise unprocessable(field, "contains NaN or infinity", "not_finite")
        if dtype.kind == "u":
            info = np.iinfo(dtype)
            if (
                (values != np.round(values)).any()
                or values.min() < info.min
                or (values.max() > info.max)
            ):
                raise unprocessable(
                    field, f"must be integers in [{info.min}, {info.max}] ({dtype})", "wrong_dtype"
                )
        array = values.astype(dtype)
    if dtype.kind == "f" and not np.isfinite(array).all():
        raise unprocessable(field, "contains NaN or infinity", "not_finite")
    return array
