"""A camera that also writes every frame it gives out to an H.264 video (PyAV), as the trial sees it."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class RecordingCamera:
    def __init__(self, camera, path: Path, fps: float):
        self.camera, self.name, self.path, self.fps = camera, camera.name, Path(path), fps
        self._container = self._stream = None
        self.frames = 0

    def read(self) -> np.ndarray:
        frame = self.camera.read()
        self._write(frame)
        return frame

    def _write(self, frame: np.ndarray) -> None:
        import av

        if self._container is None:
            self._container = av.open(str(self.path), "w")
            self._stream = self._container.add_stream("libx264", rate=round(self.fps),
                                                      options={"preset": "ultrafast", "crf": "28"})
            h, w = frame.shape[:2]
            self._stream.width, self._stream.height = w - w % 2, h - h % 2
            self._stream.pix_fmt = "yuv420p"
        h, w = self._stream.height, self._stream.width
        video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[:h, :w]), format="rgb24")
        for packet in self._stream.encode(video_frame):
            self._container.mux(packet)
        self.frames += 1

    def finish(self) -> None:
        """Flush and close the video (the camera itself stays open for the next trial)."""
        if self._container is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
            self._container = None

    def close(self) -> None:
        self.finish()
