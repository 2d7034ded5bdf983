"""Mistakes a person fixes end lerobot's tools (lerobot-record, -replay, -teleoperate) in one line and exit 2, as
cofact-client's own commands do, when they drive the PiPer plugins: no arm or leader arm on the bus, a camera that
is not connected, a dataset folder that holds another recording. lerobot's scripts let every exception reach the
interpreter, which prints its traceback; the plugins install this hook when a PiPer device is made, and it only
changes how those exceptions end the program (everything else keeps its traceback).

A missing CAN interface is named with every other one the tool's devices need (lerobot connects the leader arm
first, so its error alone would hide a missing follower), with lerobot's own flags for the simulated arms.
lerobot-record makes its dataset folder before it connects the devices: when a start fails with nothing
recorded, the folder it made is removed, so the same command can be run again without --resume.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import sys
from pathlib import Path

from cofact_piper.arm import ArmError, MissingCanInterface
from cofact_piper.cameras import CameraError

# lerobot's own refusals that name what to fix (lerobot 0.6.1): a dataset of other features on --resume
LEROBOT_MESSAGES = ("Dataset metadata compatibility check failed",)


def is_setup_mistake(exc: BaseException) -> bool:
    if isinstance(exc, (ArmError, CameraError, FileExistsError)):  # lerobot-record into an existing dataset folder
        return True
    return isinstance(exc, ValueError) and str(exc).startswith(LEROBOT_MESSAGES)


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if isinstance(exc, MissingCanInterface):
        return missing_interfaces(exc.can_name)
    if isinstance(exc, FileExistsError) and exc.filename:
        if not recorded_episodes(Path(exc.filename)):
            return (f"{exc.filename} exists but holds no recorded episode (a start that failed): remove it, or pass "
                    "another --dataset.root")
        return f"{exc.filename} exists: pass --resume=true to add to that recording, or another --dataset.root"
    if text.startswith(LEROBOT_MESSAGES):
        return features_mismatch(text)
    return text


# The CAN interfaces this tool's devices use: (the lerobot flag naming it, its value, the flag that fakes the arm)
_CAN_DEVICES: list[tuple[str, str, str]] = []


def uses_can(flag: str, can_name: str, fake_flag: str) -> None:
    """A device of this tool is on `can_name` (set by `flag`); `fake_flag` plays a simulated one instead."""
    _CAN_DEVICES.append((flag, can_name, fake_flag))


def missing_interfaces(failed: str) -> str:
    """Every CAN interface the tool's devices need that this machine lacks, the one that failed first."""
    missing = [d for d in _CAN_DEVICES if not Path("/sys/class/net", d[1]).exists()]
    missing.sort(key=lambda d: d[1] != failed)
    if not any(d[1] == failed for d in missing):
        missing.insert(0, ("--robot.can_name", failed, "--robot.fake_arm=true"))
    names = ", ".join(f"{name} ({flag})" for flag, name, _ in missing)
    fakes = " and ".join(dict.fromkeys(fake for _, _, fake in missing))
    return f"no CAN interface {names} on this machine (see `ip link`); without the arms, {fakes} play simulated ones"


def recorded_episodes(root: Path) -> int:
    """Episodes a lerobot dataset folder holds (0 for one that a failed start left with its metadata alone)."""
    try:
        info = json.loads((root / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        info = {}
    data = any((root / "data").rglob("*.parquet")) if (root / "data").is_dir() else False
    return max(int(info.get("total_episodes") or 0), int(data))


_new_dataset_root: Path | None = None


def _dataset_root_from_argv(argv: list[str]) -> Path | None:
    """lerobot-record's --dataset.root (or its default, HF_LEROBOT_HOME/--dataset.repo_id), None for other tools
    and for --resume=true (the folder is the user's recording then)."""
    if Path(argv[0]).name != "lerobot-record":
        return None
    flags: dict[str, str] = {}
    for i, token in enumerate(argv[1:], 1):
        key, eq, value = token.partition("=")
        if key.startswith("--"):
            flags[key] = value if eq else (argv[i + 1] if i + 1 < len(argv) else "")
    if flags.get("--resume", "false").lower() in ("true", "1", "yes"):
        return None
    if flags.get("--dataset.root"):
        return Path(flags["--dataset.root"])
    if flags.get("--dataset.repo_id"):  # lerobot's HF_LEROBOT_HOME, read as lerobot reads it (no lerobot import here)
        home = os.environ.get("HF_LEROBOT_HOME") or Path(os.environ.get("HF_HOME", "~/.cache/huggingface")) / "lerobot"
        return Path(home).expanduser() / flags["--dataset.repo_id"]
    return None


def _remove_failed_start() -> str:
    """Remove the dataset folder this lerobot-record made when it recorded nothing; what to add to the message."""
    root = _new_dataset_root
    if root is None or not root.is_dir() or recorded_episodes(root):
        return ""
    shutil.rmtree(root, ignore_errors=True)
    return f" (nothing was recorded: the dataset folder {root} it had made is removed)"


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


def install() -> None:
    """Once per process, in front of whatever hook was there (which still gets every other exception). Made before
    lerobot-record creates its dataset: notes whether that folder is new, so a failed start can remove it."""
    global _installed, _new_dataset_root
    if not _installed:
        from cofact_client.lerobot_notes import end_in_one_line

        end_in_one_line("piper", is_setup_mistake, lambda exc: one_line(exc) + _remove_failed_start())
        _installed = True
        root = _dataset_root_from_argv(sys.argv)
        _new_dataset_root = root if root is not None and not root.exists() else None


_installed = False
