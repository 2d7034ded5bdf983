"""lerobot's tools with this project's plugins: its start-up notes, and the mistakes a person fixes, in one line
where lerobot prints pages.

lerobot's scripts let every exception reach the interpreter, which prints its traceback: `end_in_one_line` lets a
plugin end the program on its own mistakes (no CAN interface, a base checkpoint that is not there) with one line
and exit 2, as this project's commands do; every other exception keeps its traceback.

Every lerobot command asks torchcodec for a video decoder; where FFmpeg's shared libraries are missing, lerobot logs
torchcodec's five loading tracebacks (about 40 lines) and then decodes with pyav, which works. The plugins call
`quiet_torchcodec()` when lerobot imports them (before it parses its command line), so that note is one line, once.
Pure logging: importable without lerobot.
"""

from __future__ import annotations

import atexit
import functools
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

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


_one_line_kinds: set[str] = set()


def end_in_one_line(kind: str, is_mistake: Callable[[BaseException], bool],
                    message: Callable[[BaseException], str]) -> None:
    """Once per `kind`: an uncaught exception that is_mistake() ends the program with "PROG: message(exc)" and exit
    2, after the clean-ups a normal exit runs; the hook before it gets every other exception."""
    if kind in _one_line_kinds:
        return
    _one_line_kinds.add(kind)
    sys.excepthook = functools.partial(_hook, is_mistake=is_mistake, message=message, previous=sys.excepthook)


def _hook(kind, exc, tb, is_mistake, message, previous):
    if not is_mistake(exc):
        previous(kind, exc, tb)
        return
    print(f"{Path(sys.argv[0]).name or 'lerobot'}: {message(exc)}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    atexit._run_exitfuncs()  # noqa: SLF001  (what a normal exit runs: lerobot's and the SDK's clean-ups)
    os._exit(2)  # the interpreter would exit 1 after any hook; 2 is a usage error, as everywhere in the project
