"""Mistakes a person fixes end lerobot's tools (lerobot-record, -replay, -teleoperate) in one line and exit 2, as
cofact-client's own commands do, when they drive the PiPer plugins: no arm or leader arm on the bus, a camera that
is not connected, a dataset folder that holds another recording. lerobot's scripts let every exception reach the
interpreter, which prints its traceback; the plugins install this hook when a PiPer device is made, and it only
changes how those exceptions end the program (everything else keeps its traceback).
"""

from __future__ import annotations

import ast
import atexit
import functools
import os
import re
import sys
from pathlib import Path

from cofact_piper.arm import ArmError
from cofact_piper.cameras import CameraError

# lerobot's own refusals that name what to fix (lerobot 0.6.1): a dataset of other features on --resume
LEROBOT_MESSAGES = ("Dataset metadata compatibility check failed",)


def is_setup_mistake(exc: BaseException) -> bool:
    if isinstance(exc, (ArmError, CameraError, FileExistsError)):  # lerobot-record into an existing dataset folder
        return True
    return isinstance(exc, ValueError) and str(exc).startswith(LEROBOT_MESSAGES)


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, FileExistsError) and exc.filename:
        return f"{exc.filename} exists: pass --resume=true to add to that recording, or another --dataset.root"
    if text.startswith(LEROBOT_MESSAGES):
        return features_mismatch(text)
    return text


def features_mismatch(text: str) -> str:
    """lerobot prints both feature dicts whole (kilobytes on one line); say which features differ."""
    found = re.search(r"features: expected (\{.*\}), got (\{.*\})", text)
    try:
        robot, dataset = (ast.literal_eval(g) for g in found.groups())
    except (AttributeError, ValueError, SyntaxError):
        return text[:300] + ("..." if len(text) > 300 else "")
    parts = [f"the dataset has {', '.join(sorted(dataset.keys() - robot.keys()))} that this robot does not"
             if dataset.keys() - robot.keys() else "",
             f"this robot has {', '.join(sorted(robot.keys() - dataset.keys()))} that the dataset does not"
             if robot.keys() - dataset.keys() else "",
             *(f"{k}: the dataset's is {dataset[k].get('dtype')} {tuple(dataset[k].get('shape') or ())}, this "
               f"robot's {robot[k].get('dtype')} {tuple(robot[k].get('shape') or ())}"
               for k in sorted(robot.keys() & dataset.keys())
               if (robot[k].get("dtype"), tuple(robot[k].get("shape") or ())) !=
               (dataset[k].get("dtype"), tuple(dataset[k].get("shape") or ())))]
    return ("the dataset was recorded with other features: " + "; ".join(p for p in parts if p) +
            " (record into another --dataset.root, or with the same cameras)")


def _hook(kind, exc, tb, previous):
    if not is_setup_mistake(exc):
        previous(kind, exc, tb)
        return
    print(f"{Path(sys.argv[0]).name or 'lerobot'}: {one_line(exc)}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    atexit._run_exitfuncs()  # noqa: SLF001  (what a normal exit runs: lerobot's and the SDK's clean-ups)
    os._exit(2)  # the interpreter would exit 1 after any hook; 2 is a usage error, as everywhere in the project


_installed = False


def install() -> None:
    """Once per process, in front of whatever hook was there (which still gets every other exception)."""
    global _installed
    if not _installed:
        sys.excepthook = functools.partial(_hook, previous=sys.excepthook)
        _installed = True
