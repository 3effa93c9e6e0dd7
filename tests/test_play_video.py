"""``hybrid-agent play MODEL_DIR --record-video PATH``: the first episode as an animated GIF."""

from __future__ import annotations

import builtins
import importlib.util
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

import hybrid_agent
from hybrid_agent.cli import main

MODELS = Path(hybrid_agent.__file__).parent / "assets" / "models"
HAS_PYGAME = importlib.util.find_spec("pygame") is not None
# CartPole renders through pygame; without it, the shipped Video Pinball model (ALE renders
# rgb_array itself), cut short by --max-steps.
MODEL = MODELS / ("cartpole-dqn" if HAS_PYGAME else "videopinball-dqn")
MAX_STEPS = 30


def _gif_frames(path: Path) -> int:
    with Image.open(path) as image:
        assert image.format == "GIF"
        return int(getattr(image, "n_frames", 1))


def test_play_records_the_first_episode_as_a_gif(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    video = tmp_path / "out" / "episode.gif"
    argv = ["play", str(MODEL), "--episodes", "2", "--max-steps", str(MAX_STEPS)]
    assert main([*argv, "--record-video", str(video)]) == 0
    out = capsys.readouterr().out
    lengths = [int(line.rsplit(" ", 1)[1]) for line in out.splitlines() if "length" in line]
    assert len(lengths) == 2 and max(lengths) <= MAX_STEPS
    frames = _gif_frames(video)
    assert 1 < frames <= lengths[0] + 1  # the reset's frame and one per step
    assert [p.name for p in video.parent.iterdir()] == ["episode.gif"]  # no temp file left


def test_play_without_record_video_writes_no_gif(tmp_path: Path) -> None:
    argv = ["play", str(MODEL), "--episodes", "1", "--max-steps", "5"]
    assert main(argv) == 0
    assert list(tmp_path.iterdir()) == []


def test_record_video_wants_a_gif_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["play", str(MODEL), "--episodes", "1", "--record-video", str(tmp_path / "a.mp4")]
    assert main(argv) == 2
    assert "GIF" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_classic_control_without_pygame_says_which_package(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real_import = builtins.__import__

    def no_pygame(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "pygame" or name.startswith("pygame."):
            raise ImportError("No module named 'pygame'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pygame)
    video = tmp_path / "cartpole.gif"
    argv = ["play", str(MODELS / "cartpole-dqn"), "--episodes", "1", "--max-steps", "5"]
    assert main([*argv, "--record-video", str(video)]) == 2
    err = capsys.readouterr().err
    assert "cannot render" in err and "pip install pygame" in err
    assert not video.exists()
