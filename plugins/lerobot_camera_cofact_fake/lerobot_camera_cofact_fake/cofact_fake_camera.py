"""Frames without a camera, for recording and replay dry runs: each read is the frame of the wall-clock
time since connect (like a live camera); synthetic frames draw one small table scene as the camera's view sees it
(top or wrist), playback loops."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from lerobot.cameras.camera import Camera
from lerobot.utils.errors import DeviceNotConnectedError

from cofact_piper.cameras import synthetic_frame
from lerobot_camera_cofact_fake.config_cofact_fake_camera import CofactFakeCameraConfig


class CofactFakeCamera(Camera):
    def __init__(self, config: CofactFakeCameraConfig):
        super().__init__(config)
        self.config = config
        self._frames: np.ndarray | None = None
        self._start: float | None = None

    def __str__(self) -> str:
        return f"CofactFakeCamera({self.config.playback or 'synthetic'})"

    @property
    def is_connected(self) -> bool:
        return self._start is not None

    @staticmethod
    def find_cameras() -> list[dict[str, Any]]:
        return [{"type": "cofact_fake", "id": "synthetic"}]

    def connect(self, warmup: bool = True) -> None:
        cfg = self.config
        if cfg.playback:
            frames = np.load(cfg.playback)["frames"]
            if frames.ndim != 4 or frames.shape[1:] != (cfg.height, cfg.width, 3) or frames.dtype != np.uint8:
                raise ValueError(f"{cfg.playback}: frames must be uint8 [N, {cfg.height}, {cfg.width}, 3], got "
                                 f"{frames.dtype} {list(frames.shape)}")
            self._frames = frames
        self._start = time.monotonic()

    def read(self) -> np.ndarray:
        if self._start is None:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        t = time.monotonic() - self._start
        if self._frames is not None:
            return self._frames[int(t * self.config.fps) % len(self._frames)]
        return synthetic_frame(self.config.height, self.config.width, t, self.config.seed, self.config.view)

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        if self._start is None:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self._start, self._frames = None, None
