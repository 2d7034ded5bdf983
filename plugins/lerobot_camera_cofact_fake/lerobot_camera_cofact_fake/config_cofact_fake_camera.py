from __future__ import annotations

from dataclasses import dataclass

from lerobot.cameras.configs import CameraConfig


@CameraConfig.register_subclass("cofact_fake")
@dataclass(kw_only=True)
class CofactFakeCameraConfig(CameraConfig):
    """Synthetic frames (a table with a red cube and a yellow plate, the view drifting slowly), or recorded
    frames played back from an .npz with a `frames` array [N, H, W, 3] uint8, looping at `fps`."""

    fps: int = 10
    width: int = 640
    height: int = 480
    playback: str | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8 or self.fps < 1:
            raise ValueError(f"cofact_fake camera: width/height >= 8 and fps >= 1, got {self.width}x{self.height}"
                             f" at {self.fps}")
