"""Reply cache: validated planner answers as JSON files, so a replayed episode gets the same ones.

The key is a sha256 over everything that decides an answer (model, messages, schema,
temperature, seed), so two requests share an entry only when the endpoint was asked exactly
the same thing. Files are written atomically (temporary file + ``os.replace``); a file that is
unreadable or no longer matches the answer model counts as a miss and is overwritten later.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel

T = TypeVar("T", bound=BaseModel)

CACHE_FORMAT_VERSION = 1


def cache_key(
    *,
    model: str,
    messages: list[dict[str, str]],
    schema: dict[str, Any],
    temperature: float,
    seed: int | None,
) -> str:
    blob = json.dumps(
        {
            "model": model,
            "messages": messages,
            "schema": schema,
            "temperature": temperature,
            "seed": seed,
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(blob.encode()).hexdigest()


class ReplyCache:
    """A directory of ``<key>.json`` files, each one validated answer."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        if len(key) != 64 or not all(c in "0123456789abcdef" for c in key):
            raise ValueError(f"cache key must be a sha256 hex digest, got {key!r}")
        return self.directory / f"{key}.json"

    def get(self, key: str, answer_model: type[T]) -> T | None:
        try:
            entry = json.loads(self._path(key).read_text(encoding="utf-8"))
            if entry.get("format_version") != CACHE_FORMAT_VERSION:
                return None
            return answer_model.model_validate(entry["answer"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):  # incl. ValidationError
            return None

    def put(self, key: str, answer: BaseModel) -> None:
        path = self._path(key)
        entry = {
            "format_version": CACHE_FORMAT_VERSION,
            "answer_model": type(answer).__name__,
            "answer": answer.model_dump(mode="json"),
        }
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".tmp-", suffix=".json")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(entry, f, sort_keys=True)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def __len__(self) -> int:
        return sum(1 for _ in self.directory.glob("*.json"))
