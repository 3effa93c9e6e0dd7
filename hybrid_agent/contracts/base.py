"""What every contract model shares: bounded names and texts, the two model bases, the schema hash.

Answers (what a planner returns) are frozen and reject unknown fields and non-finite numbers, so a
reply from any backend is parsed into one of them or discarded (ARCHITECTURE.md rule 1). Inputs
(what a planner is given) reject unknown fields too but stay mutable, for the loops that build
them.
"""

from __future__ import annotations

import functools
import hashlib
import json
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, StringConstraints

# Names the planner may use: ALE action meanings ("UPFIRE"), describer features ("ball_y"),
# skills ("survive"). Identifier-like and short, so no free text slips in through a name.
Name = Annotated[str, StringConstraints(min_length=1, max_length=48, pattern=r"^[A-Za-z0-9_.-]+$")]
ShortText = Annotated[str, StringConstraints(max_length=500)]

# A number field marked so is clamped into its bounds when an answer is read off the wire
# (hybrid_agent/planner/wire.py): a horizon of 10**15 means "as long as allowed", an exploration
# rate of 1.5 means "explore fully". A field without the mark rejects an out-of-range number
# (a reward weight or a threshold out of range is not a near miss but a wrong answer).
CLAMPS: dict[str, Any] = {"x-clamp": True}


class Answer(BaseModel):
    """Base of every planner answer: frozen, ``extra="forbid"``, no inf or NaN."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Input(BaseModel):
    """Base of what a planner is given: ``extra="forbid"``, no inf or NaN, not frozen."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def answer_schema(model: type[BaseModel]) -> dict[str, Any]:
    """JSON Schema of an answer model, as sent for structured output."""
    return model.model_json_schema()


@functools.cache
def schema_hash(model: type[BaseModel]) -> str:
    """Stable short hash of an answer model's schema (recorded with every planner call).

    Cached: building a pydantic JSON schema costs milliseconds and the models never change.
    """
    blob = json.dumps(answer_schema(model), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
