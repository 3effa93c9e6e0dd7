"""Episode videos as animated GIF: plays in every browser, needs only Pillow (a matplotlib
dependency), no codec. Atari frames have few colours, so one shared palette loses nothing
visible and keeps encoding fast.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from PIL import Image

from hybrid_agent.envs import env_family

GIF_MEDIA_TYPE = "image/gif"
MEDIA_TYPES = {".gif": GIF_MEDIA_TYPE, ".webp": "image/webp", ".mp4": "video/mp4"}
# Real-time playback: Atari runs at 60 Hz and one agent step is 4 frames; classic control
# steps 0.02 s (CartPole's tau). GIF delays are in 10 ms units and browsers slow anything
# below 20 ms down to 100 ms, hence the floor.
STEP_MS = {"atari": 4000 / 60, "classic_control": 20.0}
MIN_FRAME_MS = 20


def frame_ms(env_id: str, steps: int, frames: int) -> int:
    """Delay per frame so that ``frames`` frames play ``steps`` agent steps in real time."""
    per_step = STEP_MS[env_family(env_id)]
    return max(MIN_FRAME_MS, round(per_step * max(steps, 1) / max(frames, 1) / 10) * 10)


def encode_gif(frames: Sequence[np.ndarray], *, delay_ms: int) -> bytes:
    """An endlessly looping GIF of ``frames`` (H x W x 3 uint8 arrays, all the same size)."""
    if not frames:
        raise ValueError("no frames to encode")
    first = Image.fromarray(np.asarray(frames[0], dtype=np.uint8), "RGB")
    palette = first.quantize(colors=256, dither=Image.Dither.NONE)
    images = [palette] + [
        Image.fromarray(np.asarray(f, dtype=np.uint8), "RGB").quantize(
            palette=palette, dither=Image.Dither.NONE
        )
        for f in frames[1:]
    ]
    out = io.BytesIO()
    images[0].save(
        out,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=delay_ms,
        loop=0,
        disposal=1,
        optimize=False,
    )
    return out.getvalue()
