"""lerobot's tools with this project's plugins: its start-up notes in one line where lerobot prints pages.

Every lerobot command asks torchcodec for a video decoder; where FFmpeg's shared libraries are missing, lerobot logs
torchcodec's five loading tracebacks (about 40 lines) and then decodes with pyav, which works. The plugins call
`quiet_torchcodec()` when lerobot imports them (before it parses its command line), so that note is one line, once.
Pure logging: importable without lerobot.
"""

from __future__ import annotations

import logging

TORCHCODEC_NOTE = "'torchcodec' is installed but cannot be loaded"
ONE_LINE = ("torchcodec cannot load here (FFmpeg's shared libraries are missing); lerobot decodes video with pyav "
            "(install FFmpeg's libraries to use torchcodec)")


class _OneLineTorchcodecNote(logging.Filter):
    def __init__(self) -> None:
        super().__init__()
        self.shown = False

    def filter(self, record: logging.LogRecord) -> bool:
        if TORCHCODEC_NOTE not in str(record.msg):
            return True
        if self.shown:
            return False
        self.shown = True
        record.msg, record.args, record.exc_info = ONE_LINE, (), None
        return True


def quiet_torchcodec() -> None:
    """Once per process: lerobot's torchcodec fallback note as one line."""
    logger = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, _OneLineTorchcodecNote) for f in logger.filters):
        logger.addFilter(_OneLineTorchcodecNote())
