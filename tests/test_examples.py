"""The scripts of examples/ run as a user runs them: ``python examples/NAME.py`` in a fresh
interpreter, in a temporary working directory, with a timeout.

- train_cartpole.py: learns, evaluates, saves, loads and predicts (the saved model exists).
- pinball_hierarchy.py: the shipped Video Pinball executor under the rules planner, 300 steps.
- http_client.py: against a real server (tests/server_fixture.py), one CartPole episode.
- train_cartpole.py again with the extras' packages blocked (an import hook, not a fresh
  venv): the learner needs none of them.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from server_fixture import run_server, server_settings_for

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
TIMEOUT_S = 240
# The optional extras' packages and the test tools: none is needed to train.
EXTRAS = (
    "psycopg",
    "ray",
    "stable_baselines3",
    "sb3_contrib",
    "tensorboard",
    "torch.utils.tensorboard",
    "matplotlib",
    "pytest",
)
BLOCKER = """
import importlib.abc, runpy, sys
BLOCKED = {blocked!r}

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + ".") for b in BLOCKED):
            raise ImportError(f"{{name}} is blocked: an extra's package")
        return None

sys.meta_path.insert(0, Blocker())
sys.argv = [{script!r}]
runpy.run_path({script!r}, run_name="__main__")
assert not any(m == b or m.startswith(b + ".") for m in sys.modules for b in BLOCKED)
"""


def _run(args: list[str], cwd: Path) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert out.returncode == 0, f"{args} failed:\n{out.stdout}\n{out.stderr}"
    return out.stdout


def test_train_cartpole(tmp_path: Path) -> None:
    out = _run([str(EXAMPLES / "train_cartpole.py")], tmp_path)
    assert re.search(r"evaluation: \d+\.\d \+/- \d+\.\d", out), out
    assert re.search(r"one episode with the loaded model: \d+", out), out
    assert (tmp_path / "cartpole-model" / "meta.json").is_file()


def test_pinball_hierarchy(tmp_path: Path) -> None:
    out = _run([str(EXAMPLES / "pinball_hierarchy.py")], tmp_path)
    match = re.search(r"return (\d+) over (\d+) steps", out)
    assert match is not None, out
    assert 0 < int(match.group(2)) <= 300
    assert re.search(r"^step 1 \(rules\):", out, re.MULTILINE), out  # the first strategy


def test_http_client(tmp_path: Path) -> None:
    with run_server(server_settings_for(tmp_path)) as server:
        out = _run([str(EXAMPLES / "http_client.py"), "--base-url", server.base_url], tmp_path)
        session = re.search(r"session (\w+): model cartpole-dqn", out)
        assert session is not None, out
        assert server.client.get(f"/v1/sessions/{session.group(1)}").status_code == 404  # closed
    match = re.search(r"^return (\d+)$", out, re.MULTILINE)
    assert match is not None and int(match.group(1)) >= 1, out


def test_train_cartpole_with_the_extras_packages_blocked(tmp_path: Path) -> None:
    script = str(EXAMPLES / "train_cartpole.py")
    out = _run(["-c", BLOCKER.format(blocked=EXTRAS, script=script)], tmp_path)
    assert "one episode with the loaded model" in out, out
