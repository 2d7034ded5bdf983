"""lerobot's `--robot.type=TYPE --robot.FIELD=VALUE ...` parsed as lerobot-record parses them (draccus over the
RobotConfig choice registry, after registering lerobot's robot types and the installed plugins), with each mistake
in one line instead of draccus's usage page."""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
from dataclasses import make_dataclass

log = logging.getLogger(__name__)

PREFIX = "--robot."
# the modules whose import registers lerobot's own robot types and cameras (as lerobot-record imports them)
LEROBOT_MODULES = tuple(f"lerobot.robots.{m}" for m in (
    "bi_openarm_follower", "bi_rebot_b601_follower", "bi_so_follower", "earthrover_mini_plus", "hope_jr",
    "koch_follower", "lekiwi", "omx_follower", "openarm_follower", "reachy2", "rebot_b601_follower", "so_follower",
    "unitree_g1")) + tuple(f"lerobot.cameras.{m}" for m in ("opencv", "realsense", "zmq", "reachy2_camera"))


class RobotFlagsError(ValueError):
    """The --robot.* flags do not describe a robot this machine knows (the message is one line)."""


def known_robot_types() -> list[str]:
    """Every robot type lerobot can build here: its own and the installed plugins' (lerobot_robot_*)."""
    from lerobot.robots.config import RobotConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    for module in LEROBOT_MODULES:
        try:
            importlib.import_module(module)
        except ImportError as exc:  # a type whose SDK is not installed: not offered
            log.debug("lerobot module %s not importable: %s", module, exc)
    register_third_party_plugins()
    return sorted(RobotConfig.get_known_choices())


def split_flags(tokens: list[str]) -> list[str]:
    """The --robot.* flags among `tokens` (a flag's value may follow it); RobotFlagsError names any other token."""
    flags, i = [], 0
    while i < len(tokens):
        token = tokens[i]
        if not token.startswith(PREFIX):
            raise RobotFlagsError(f"unrecognized argument {token!r} (lerobot's flags start with {PREFIX})")
        flags.append(token)
        if "=" not in token and i + 1 < len(tokens) and not tokens[i + 1].startswith("--"):
            flags.append(tokens[i + 1])
            i += 1
        i += 1
    return flags


def robot_type(flags: list[str]) -> str | None:
    for i, token in enumerate(flags):
        key, eq, value = token.partition("=")
        if key == PREFIX + "type":
            return value if eq else (flags[i + 1] if i + 1 < len(flags) else "")
    return None


def parse_robot_config(tokens: list[str]):
    """The RobotConfig the flags describe (not yet a Robot: lerobot's make_robot_from_config builds that)."""
    import draccus
    from draccus.utils import DecodingError
    from lerobot.robots.config import RobotConfig

    flags_class = make_dataclass("RobotFlags", [("robot", RobotConfig)])  # lerobot-record's `robot:` field alone
    flags = split_flags(tokens)
    known = known_robot_types()
    name = robot_type(flags)
    if name not in known:
        given = "no --robot.type" if name is None else f"--robot.type={name} is not a robot type lerobot knows here"
        raise RobotFlagsError(f"{given}; known: {', '.join(known)}")
    page = io.StringIO()
    try:
        with contextlib.redirect_stderr(page):
            return draccus.parse(config_class=flags_class, args=flags).robot
    except SystemExit:  # argparse's refusal: its last line names the flag
        lines = [line for line in page.getvalue().splitlines() if line.strip()]
        raise RobotFlagsError(lines[-1].split("error: ", 1)[-1] if lines else "bad --robot flags") from None
    except (DecodingError, ValueError, TypeError) as exc:  # a value that is not its field's type
        raise RobotFlagsError(" ".join(str(exc).split())) from None
