"""Cameras: Intel RealSense through pyrealsense2, or recorded frames played back (tests, dry runs)."""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Protocol

import numpy as np


class CameraError(RuntimeError):
    """A camera that cannot be opened or gives no frame."""


class Camera(Protocol):
    name: str

    def read(self) -> np.ndarray:
        """The newest colour frame, uint8 [H, W, 3] RGB."""

    def close(self) -> None: ...


def list_realsense_devices() -> list[str]:
    """Serial numbers of the connected RealSense devices (empty without pyrealsense2 or devices)."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        return []
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


class RealSenseCamera:
    def __init__(self, serial: str, width: int = 640, height: int = 480, fps: int = 30, timeout_ms: int = 1000):
        import pyrealsense2 as rs

        self.name = f"realsense:{serial}"
        self._timeout_ms = timeout_ms
        self._pipeline = rs.pipeline()
        cfg = rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            self._pipeline.start(cfg)
        except RuntimeError as exc:
            raise CameraError(f"cannot start RealSense {serial}: {exc}") from exc

    def read(self) -> np.ndarray:
        try:
            frames = self._pipeline.wait_for_frames(self._timeout_ms)
        except RuntimeError as exc:
            raise CameraError(f"{self.name}: no frame within {self._timeout_ms} ms") from exc
        return np.asanyarray(frames.get_color_frame().get_data()).copy()

    def close(self) -> None:
        self._pipeline.stop()


class RecordedCamera:
    """Plays back recorded frames (a list, or an .npz with a `frames` array), looping."""

    def __init__(self, frames: list[np.ndarray] | np.ndarray | str | Path, name: str = "recorded",
                 fps: float | None = None):
        if isinstance(frames, (str, Path)):
            frames = np.load(frames)["frames"]
        self._frames = [np.asarray(f, dtype=np.uint8) for f in frames]
        if not self._frames:
            raise CameraError("a recorded camera needs at least one frame")
        self.name = name
        self._fps = fps
        self._start = time.monotonic()
        self._i = 0

    def read(self) -> np.ndarray:
        if self._fps:  # follow the wall clock, like a live camera
            i = int((time.monotonic() - self._start) * self._fps)
        else:
            i, self._i = self._i, self._i + 1
        return self._frames[i % len(self._frames)]

    def close(self) -> None:
        """Nothing to release: the frames are in memory."""


@functools.lru_cache(maxsize=8)
def _scene(height: int, width: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The static scene (a wooden table, a yellow plate, a red cube) and a bank of sensor-noise frames."""
    frame = np.empty((height, width, 3), dtype=np.int16)
    frame[:] = (150, 110, 70)
    yy, xx = np.mgrid[0:height, 0:width]
    plate = (yy - 0.6 * height) ** 2 + (xx - 0.65 * width) ** 2 < (0.15 * min(height, width)) ** 2
    frame[plate] = (230, 200, 40)
    s = max(2, int(0.08 * min(height, width)))
    top, left = int(0.35 * height), int(0.3 * width)
    frame[top:top + s, left:left + s] = (200, 30, 30)
    noise = np.random.default_rng(seed).integers(-6, 7, (4, height, width, 3)).astype(np.int16)
    return frame, noise


def synthetic_frame(height: int, width: int, t: float, seed: int = 0) -> np.ndarray:
    """A fake camera's frame at time t: the scene, the view drifting a few pixels over time, with sensor noise
    (compresses like a real scene, unlike pure noise)."""
    scene, noise = _scene(height, width, seed)
    dx = int(0.05 * width * np.sin(0.5 * t))
    frame = np.roll(scene, dx, axis=1) + noise[int(t * 30) % len(noise)]
    return np.clip(frame, 0, 255).astype(np.uint8)


class SyntheticCamera:
    """synthetic_frame() of the wall-clock time since it was made, like a live camera."""

    def __init__(self, name: str = "synthetic", width: int = 640, height: int = 480, seed: int = 0):
        self.name, self.width, self.height, self.seed = name, width, height, seed
        self._start = time.monotonic()

    def read(self) -> np.ndarray:
        return synthetic_frame(self.height, self.width, time.monotonic() - self._start, self.seed)

    def close(self) -> None:
        """Nothing to release."""


def open_cameras(top: str | None, wrist: str | None) -> tuple[Camera, Camera]:
    """The two RealSense cameras; default: the first two devices found (with a clear message)."""
    found = list_realsense_devices()
    if top is None or wrist is None:
        if len(found) < 2:
            raise CameraError(f"need two RealSense cameras, found {len(found)}: {found or 'none'}; "
                              "pass --top-camera/--wrist-camera serials")
        top = top or found[0]
        wrist = wrist or next(s for s in found if s != top)
    return RealSenseCamera(top), RealSenseCamera(wrist)
