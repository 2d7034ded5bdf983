from __future__ import annotations

from dataclasses import dataclass

from lerobot.cameras.configs import CameraConfig


@CameraConfig.register_subclass("cofact_fake")
@dataclass(kw_only=True)
class CofactFakeCameraConfig(CameraConfig):
    """Synthetic frames of one fake scene (a table with a red cube and a yellow plate, the view drifting slowly) as
    the camera `view` sees it ("top": the whole table; "wrist": close to the cube, the gripper's fingers in view), or
    recorded frames played back from an .npz with a `frames` array [N, H, W, 3] uint8, looping at `fps`. `seed`:
    the sensor noise."""

    fps: int = 10
    width: int = 640
    height: int = 480
    playback: str | None = None
    seed: int = 0
    view: str = "top"

    def __post_init__(self) -> None:
        from cofact_piper.cameras import VIEWS

        if self.view not in VIEWS:
            raise ValueError(f"cofact_fake camera: view {self.view!r}, expected one of {', '.join(VIEWS)}")
        if self.width < 8 or self.height < 8 or self.fps < 1:
            raise ValueError(f"cofact_fake camera: width/height >= 8 and fps >= 1, got {self.width}x{self.height}"
                             f" at {self.fps}")
