"""``hybrid-agent --version`` and ``python -m hybrid_agent`` (the library's commands)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

import hybrid_agent
from api.cli import main as console_main
from hybrid_agent.cli import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
VERSION_LINE = f"hybrid-agent {hybrid_agent.__version__}"


def _module(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hybrid_agent", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


def test_python_dash_m_prints_the_version() -> None:
    out = _module("--version")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == VERSION_LINE


def test_python_dash_m_offers_the_library_commands_and_points_at_serve() -> None:
    out = _module("--help")
    assert out.returncode == 0, out.stderr
    for name in COMMANDS:
        assert name in out.stdout
    assert "hybrid-agent serve" in out.stdout
    refused = _module("serve")
    assert refused.returncode == 2 and "invalid choice: 'serve'" in refused.stderr


@pytest.mark.parametrize("entry", [main, console_main], ids=["library", "console_script"])
def test_both_parsers_print_the_version(
    entry: Callable[[Sequence[str]], int], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        entry(["--version"])
    assert exited.value.code == 0
    assert capsys.readouterr().out.strip() == VERSION_LINE


def test_the_console_script_prints_the_version() -> None:
    script = shutil.which("hybrid-agent", path=str(Path(sys.executable).parent))
    if script is None:
        pytest.skip("the hybrid-agent console script is not installed next to this Python")
    out = subprocess.run([script, "--version"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == VERSION_LINE
