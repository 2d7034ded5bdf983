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


VIEWS = ("top", "wrist")
# The wrist camera looks down at the cube from close by: this part of the top view, magnified, with the gripper's
# fingers in the lower corners (one fake scene, two cameras: a policy trained on them can tell the views apart).
WRIST_CENTRE, WRIST_ZOOM = (0.42, 0.4), 2.5  # (row, column) as fractions of the top view; magnification
TABLE, PLATE, CUBE, FINGERS = (150, 110, 70), (230, 200, 40), (200, 30, 30), (60, 60, 66)


def _table_scene(rows: np.ndarray, cols: np.ndarray, height: int, width: int) -> np.ndarray:
    """The colours of the fake table scene (a wooden table with grain, a yellow plate, a red cube) at positions given
    in the top view's pixels."""
    frame = np.empty((*rows.shape, 3), dtype=np.int16)
    frame[:] = TABLE
    frame += (8 * np.sin(cols * (12.0 / width) + 3 * np.sin(rows * (2.0 / height)))).astype(np.int16)[..., None]
    plate = (rows - 0.6 * height) ** 2 + (cols - 0.65 * width) ** 2 < (0.15 * min(height, width)) ** 2
    frame[plate] = PLATE
    s = max(2, int(0.08 * min(height, width)))
    top, left = int(0.35 * height), int(0.3 * width)
    frame[(rows >= top) & (rows < top + s) & (cols >= left) & (cols < left + s)] = CUBE
    return frame


@functools.lru_cache(maxsize=8)
def _scene(height: int, width: int, seed: int, view: str = "top") -> tuple[np.ndarray, np.ndarray]:
    """One camera's view of the static scene (rendered at twice the width, so the view can drift) and a bank of
    sensor-noise frames."""
    rows, cols = np.mgrid[0:height, 0:2 * width].astype(np.float64)
    cols -= width / 2
    if view == "wrist":
        rows = WRIST_CENTRE[0] * height + (rows - height / 2) / WRIST_ZOOM
        cols = WRIST_CENTRE[1] * width + (cols - width / 2) / WRIST_ZOOM
    frame = _table_scene(rows, cols, height, width)
    if view == "wrist":
        yy, xx = np.mgrid[0:height, 0:2 * width]
        xx = xx - width / 2
        jaw = (yy > 0.72 * height) & ((np.abs(xx - 0.22 * width) < 0.08 * width)
                                      | (np.abs(xx - 0.78 * width) < 0.08 * width))
        frame[jaw] = FINGERS
    noise = np.random.default_rng(seed).integers(-6, 7, (4, height, width, 3)).astype(np.int16)
    return frame, noise


def synthetic_frame(height: int, width: int, t: float, seed: int = 0, view: str = "top") -> np.ndarray:
    """A fake camera's frame at time t: its view of the scene ("top": the whole table; "wrist": close to the cube,
    the gripper's fingers in view), drifting a few pixels over time, with sensor noise (compresses like a real
    scene, unlike pure noise)."""
    if view not in VIEWS:
        raise ValueError(f"fake camera view {view!r}: expected one of {', '.join(VIEWS)}")
    scene, noise = _scene(height, width, seed, view)
    dx = int(0.05 * width * np.sin(0.5 * t)) + width // 2
    frame = scene[:, dx:dx + width] + noise[int(t * 30) % len(noise)]
    return np.clip(frame, 0, 255).astype(np.uint8)


class SyntheticCamera:
    """synthetic_frame() of the wall-clock time since it was made, like a live camera."""

    def __init__(self, name: str = "synthetic", width: int = 640, height: int = 480, seed: int = 0,
                 view: str = "top"):
        self.name, self.width, self.height, self.seed, self.view = name, width, height, seed, view
        self._start = time.monotonic()

    def read(self) -> np.ndarray:
        return synthetic_frame(self.height, self.width, time.monotonic() - self._start, self.seed, self.view)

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
