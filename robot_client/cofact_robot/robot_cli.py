"""`cofact-client robot --robot.type=TYPE [--robot.FIELD=VALUE ...] --task "..."`: run a served policy on any robot
lerobot can build (its own types and the installed lerobot_robot_* plugins), through the client runtime's robot loop:
the same fixed rate, action watchdog, stale-feedback hold, safety filter and report as `cofact-client piper`.

The wire keys, image size and state length come from the server's metadata; the robot's cameras go to the server's
image keys in order (--cameras picks and orders them). The safety filter clamps each action entry into the limits
the robot's config declares (lerobot's `joint_limits`) and, with --max-speed, limits how fast each may change; the
robot's own `send_action` limits (lerobot's `max_relative_target`, the PiPer's safety layer) apply after it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

PROG = "cofact-client robot"


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    from cofact_client import cli_args

    p = subparsers.add_parser("robot", help="drive any lerobot Robot (--robot.type=TYPE ...)", description=__doc__,
                              usage="cofact-client robot --robot.type=TYPE [--robot.FIELD=VALUE ...] --task TEXT "
                              "[options]", formatter_class=cli_args.DefaultsHelpFormatter)
    p.add_argument("--task", required=True, help="the instruction the policy gets")
    cli_args.add_connection_arguments(p, wait_s=30.0)
    p.add_argument("--hz", type=float, default=10.0, help="control rate")
    cli_args.add_chunking_arguments(p, simulated_delay=False)  # a robot's delay is real
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--action-deadline-s", type=float, default=1.0,
                   help="actions of a chunk observed longer ago than this are not executed: the robot holds")
    p.add_argument("--feedback-deadline-s", type=float, default=0.25,
                   help="an observation that fails or takes longer than this is stale: nothing is sent")
    p.add_argument("--max-speed", type=float, default=None, metavar="UNITS_PER_S",
                   help="the most any action entry may change per second, in the action's units (default: no rate "
                   "limit here, the robot's own apply)")
    p.add_argument("--cameras", default=None, metavar="NAME,NAME",
                   help="the robot's cameras for the server's image keys, in the server's order (default: all, in "
                   "the robot's order)")
    cli_args.add_intervention_arguments(p)
    p.add_argument("--dry-run", action="store_true", help="run everything, send no action (the robot's own connect "
                   "may still move it, to its home pose say)")
    p.add_argument("--record", default=None, help="write steps.jsonl and report.json here")
    p.set_defaults(run=run, forwarded_prefix="--robot.")
    return p


@dataclass(frozen=True)
class RobotRun:
    """The command line, parsed once (after the server's metadata, which settles the real-time chunking horizon)."""

    task: str
    hz: float
    replan_steps: int
    max_steps: int
    action_deadline_s: float
    feedback_deadline_s: float
    max_speed: float | None
    cameras: tuple[str, ...] | None
    cofact: dict
    rtc: bool
    rtc_horizon: int | None
    dry_run: bool
    record: Path | None


def run(args: argparse.Namespace) -> int:
    from cofact_client import cli_args
    from cofact_robot.robot_flags import RobotFlagsError, parse_robot_config

    if args.max_speed is not None and not args.max_speed > 0:
        return _fail(f"--max-speed {args.max_speed}: expected a number > 0")
    try:  # before the server: a robot this machine cannot build needs no connection
        robot_config = parse_robot_config(list(args.forwarded))
    except RobotFlagsError as exc:
        return _fail(str(exc))
    policy = cli_args.connect_or_report(args, PROG)
    if policy is None:
        return 2
    try:
        meta = cli_args.metadata_or_report(policy, PROG)
        cofact = None if meta is None else cli_args.params_or_report(args, meta, PROG)
        if cofact is None:
            return 2
        problem = cli_args.chunking_problem(args, meta)
        if problem:
            return _fail(problem)
        cli_args.resolve_rtc_horizon(args, meta, cofact)
        settings = RobotRun(args.task, args.hz, args.replan_steps, args.max_steps, args.action_deadline_s,
                            args.feedback_deadline_s, args.max_speed,
                            tuple(c for c in args.cameras.split(",") if c) if args.cameras else None, cofact,
                            args.rtc, args.rtc_horizon, args.dry_run, Path(args.record) if args.record else None)
        return drive(settings, robot_config, policy, meta)
    finally:
        policy.close()


def _fail(message: str, code: int = 2) -> int:
    print(f"{PROG}: {' '.join(message.split())}", file=sys.stderr)
    return code


def drive(settings: RobotRun, robot_config, policy, meta) -> int:
    """Build the robot, check it fits the server's checkpoint, connect it, run one episode, disconnect it."""
    from lerobot.robots import make_robot_from_config

    from cofact_client.runtime.action_limits import LimitFilter
    from cofact_client.runtime.robot_loop import LoopConfig, RobotLoop
    from cofact_client.runtime.safe_robot import WireLayout
    from cofact_robot.lerobot_robot import LerobotRobot, declared_limits

    name = robot_config.type
    try:
        robot = make_robot_from_config(robot_config)
        environment = LerobotRobot(robot, settings.cameras)
        wire = WireLayout.from_metadata(meta, environment.cameras)
        limits = declared_limits(robot, settings.max_speed)
    except (ValueError, TypeError, ImportError, RuntimeError) as exc:
        return _fail(f"{name}: {exc}")
    if meta.action_dim < environment.action_dims:
        return _fail(f"the checkpoint's actions have {meta.action_dim} entries; {name} takes "
                     f"{environment.action_dims} ({', '.join(environment.action_keys)})")
    if len(environment.state_keys) > meta.state_dim:
        return _fail(f"the checkpoint's state has {meta.state_dim} entries; {name} reports "
                     f"{len(environment.state_keys)} ({', '.join(environment.state_keys)})")
    try:
        robot.connect()
    except (ConnectionError, OSError, RuntimeError, ValueError) as exc:  # no device, a busy port, a refused start
        return _fail(f"cannot connect {name}: {exc}")
    steps_file = None
    if settings.record:
        settings.record.mkdir(parents=True, exist_ok=True)
        steps_file = (settings.record / "steps.jsonl").open("a")
    cfg = LoopConfig(instruction=settings.task, wire=wire, hz=settings.hz, replan_steps=settings.replan_steps,
                     max_steps=settings.max_steps, dry_run=settings.dry_run,
                     action_deadline_s=settings.action_deadline_s, feedback_deadline_s=settings.feedback_deadline_s,
                     cofact=settings.cofact, rtc=settings.rtc, rtc_horizon=settings.rtc_horizon)
    loop = RobotLoop(environment, LimitFilter(limits), policy, cfg,
                     recorder=(lambda r: steps_file.write(json.dumps(r) + "\n")) if steps_file else None)
    previous = {s: signal.signal(s, lambda signum, frame: loop.stop_requested.set())
                for s in (signal.SIGINT, signal.SIGTERM)}  # stop at the next tick; the robot's disconnect stops it
    try:
        print(f"running {settings.task!r} on {name} at {settings.hz:g} Hz for up to {settings.max_steps} steps"
              f"{' (dry run: no actions sent)' if settings.dry_run else ''}; Ctrl-C stops", flush=True)
        report = loop.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        robot.disconnect()
        if steps_file:
            steps_file.close()
    applied = (loop.broker.last_reply or {}).get("cofact") or {}
    summary = {**vars(report), "robot": name, "instruction": settings.task, "dry_run": settings.dry_run,
               "action_keys": list(environment.action_keys), "max_speed": settings.max_speed, "cofact": cfg.cofact,
               "applied": {k: applied[k] for k in ("mode", "gamma", "beta") if k in applied} or None}
    print(json.dumps(summary, indent=2))
    if settings.record:
        (settings.record / "report.json").write_text(json.dumps(summary, indent=2))
    return 0
