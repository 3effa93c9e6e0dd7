"""The learner needs no extra: a virtual environment with the core dependencies alone (what
``make run`` installs: ``torch==2.13.0``, then ``pip install -e .``, no extras) trains CartPole
through ``from hybrid_agent import DQN`` on a Gymnasium env object.

The environment is built once per version of ``pyproject.toml`` under ``.venv-core/`` (about
3.5 minutes on 2 cores with pip's cache warm; ignored by git) and reused by later runs, so a
cached test run pays only for the few hundred training steps.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".venv-core"
EXTRAS = ("psycopg", "ray", "stable_baselines3", "tensorboard", "pytest", "mkdocs", "importlinter")


def _core_python() -> Path:
    """The core-only interpreter, (re)built when pyproject.toml changed since it was made."""
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:16]
    python, stamp = VENV / "bin" / "python", VENV / f".built-{digest}"
    if stamp.is_file() and python.is_file():
        return python
    shutil.rmtree(VENV, ignore_errors=True)
    subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True)
    pip = [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    try:  # as `make run` does: the pinned torch first, then the project with no extras
        subprocess.run([*pip, "torch==2.13.0"], check=True, timeout=1800)
        subprocess.run([*pip, "-e", str(ROOT)], check=True, timeout=1800)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as error:
        shutil.rmtree(VENV, ignore_errors=True)
        pytest.skip(f"could not build the core-only venv (no package index?): {error}")
    stamp.touch()
    return python


def test_a_core_only_install_trains_cartpole_through_the_public_api(tmp_path: Path) -> None:
    python = _core_python()
    script = textwrap.dedent(
        f"""
        import importlib.util, sys
        missing = [m for m in {EXTRAS!r} if importlib.util.find_spec(m) is not None]
        assert not missing, f"extras' packages installed in the core venv: {{missing}}"
        import gymnasium
        from hybrid_agent import DQN
        model = DQN("cartpole", gymnasium.make("CartPole-v1"), seed=0)
        model.learn(total_timesteps=400)
        obs, _ = gymnasium.make("CartPole-v1").reset(seed=0)
        action, state = model.predict(obs)
        assert action in (0, 1) and state is None
        print("steps", model.num_timesteps, "updates", model.update.n_updates)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [str(python), "-c", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert "steps 400" in out.stdout
