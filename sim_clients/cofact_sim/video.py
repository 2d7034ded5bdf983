"""Episode videos: agent view and wrist view side by side, instruction and outcome written on them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw


def annotate(frames: list[tuple[np.ndarray, np.ndarray]], instruction: str, outcome: str) -> list[np.ndarray]:
    out = []
    for agent, wrist in frames:
        pair = np.concatenate([agent, wrist], axis=1)
        canvas = Image.new("RGB", (pair.shape[1], pair.shape[0] + 36), (0, 0, 0))
        canvas.paste(Image.fromarray(pair), (0, 36))
        draw = ImageDraw.Draw(canvas)
        draw.text((4, 2), instruction[:80], fill=(255, 255, 255))
        draw.text((4, 18), outcome, fill=(120, 255, 120) if outcome.startswith("success") else (255, 120, 120))
        out.append(np.asarray(canvas))
    return out


def write_mp4(path: Path, frames: list[np.ndarray], fps: int = 10) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, frames, fps=fps, codec="libx264", macro_block_size=1)
