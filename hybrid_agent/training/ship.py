"""Ship a trained checkpoint with the package: weights + meta.json with lineage and scores.

    python -m hybrid_agent.training.ship CHECKPOINT_DIR --name videopinball-dqn
        [--arms benchmarks/results/videopinball_arms.json] [--lineage KEY=TEXT ...]

Copies ``model.safetensors`` and rewrites ``meta.json`` into
``hybrid_agent/assets/models/<name>/`` (atomically, as every checkpoint is written), adding
``lineage`` (where the weights came from) and, from a ``benchmarks.videopinball_arms`` result,
each arm's mean/median/std as ``metrics`` (``arms.<arm>.mean`` ...). The service registers
every directory there at startup (source ``shipped``) and prefers it for its env.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from hybrid_agent.contracts.checkpoint import META_FILE, MODEL_FILE
from hybrid_agent.executor.checkpoint import read_meta, write_json
from hybrid_agent.store.models_registry import MODEL_NAME, SHIPPED_MODELS_DIR

MAX_SHIPPED_BYTES = 8 * 1024 * 1024


def arm_metrics(arms_json: Path) -> dict[str, float]:
    """``arms.<arm>.{mean,median,std,games}`` from a videopinball_arms result file."""
    arms = json.loads(arms_json.read_text())["arms"]
    out: dict[str, float] = {}
    for arm, result in arms.items():
        for key in ("mean", "median", "std", "games"):
            out[f"arms.{arm}.{key}"] = float(result[key])
    return out


def ship(
    checkpoint: Path,
    name: str,
    *,
    lineage: dict[str, str],
    metrics: dict[str, float],
    root: Path = SHIPPED_MODELS_DIR,
) -> Path:
    if not MODEL_NAME.fullmatch(name):
        raise ValueError(f"--name: {name!r} must match {MODEL_NAME.pattern}")
    meta = read_meta(checkpoint)  # validates the checkpoint's metadata
    weights = checkpoint / MODEL_FILE
    if weights.stat().st_size > MAX_SHIPPED_BYTES:
        raise ValueError(f"{weights}: {weights.stat().st_size} bytes, over the 8 MB budget")
    updated = meta.model_copy(
        update={"lineage": {**meta.lineage, **lineage}, "metrics": {**meta.metrics, **metrics}}
    )
    root.mkdir(parents=True, exist_ok=True)
    target = root / name
    staging = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=root))
    staging.chmod(0o755)  # mkdtemp makes it private; a shipped model is read by every user
    try:
        shutil.copyfile(weights, staging / MODEL_FILE)
        write_json(staging / META_FILE, updated.model_dump(mode="json"))
        if target.exists():
            shutil.rmtree(target)
        staging.rename(target)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return target


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hybrid_agent.training.ship", description=__doc__)
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--name", required=True)
    p.add_argument("--arms", type=Path, help="a benchmarks.videopinball_arms result JSON")
    p.add_argument("--lineage", action="append", default=[], metavar="KEY=TEXT")
    args = p.parse_args(argv)
    lineage = {}
    for item in args.lineage:
        key, sep, text = item.partition("=")
        if not sep:
            p.error(f"--lineage {item!r}: expected KEY=TEXT")
        lineage[key] = text
    metrics = arm_metrics(args.arms) if args.arms is not None else {}
    try:
        target = ship(args.checkpoint, args.name, lineage=lineage, metrics=metrics)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(target)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
