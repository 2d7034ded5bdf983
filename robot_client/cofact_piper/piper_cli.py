"""`cofact-client piper`: run a served policy on an AgileX PiPer with two RealSense cameras."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cofact_client.connection_settings import Connection
    from cofact_piper.piper_settings import ArmSettings, Control, PiperRun


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cofact_client import cli_args

    p.add_argument("--task", default=None, help="I, II, III, IV or A-1 .. A-9 (see --list-tasks)")
    p.add_argument("--instruction", default=None, help="free-text instruction instead of a task id")
    p.add_argument("--list-tasks", action="store_true")
    cli_args.add_connection_arguments(p, wait_s=30.0)
    p.add_argument("--can", default="can0", help="CAN interface of the arm")
    p.add_argument("--virtual-can", action="store_true",
                   help="talk to the arm over python-can's virtual bus (something else must play the arm there)")
    p.add_argument("--fake-arm", action="store_true",
                   help="simulate the PiPer on a virtual bus (implies --virtual-can): dry-run the whole loop")
    p.add_argument("--fake-cameras", action="store_true", help="synthetic frames instead of cameras")
    p.add_argument("--top-camera", default=None, help="RealSense serial of the overhead camera")
    p.add_argument("--wrist-camera", default=None, help="RealSense serial of the wrist camera")
    p.add_argument("--camera-playback", nargs=2, default=None, metavar=("TOP.npz", "WRIST.npz"),
                   help="play recorded frames instead of live cameras")
    p.add_argument("--hz", type=float, default=10.0)
    cli_args.add_chunking_arguments(p, simulated_delay=False)  # a robot's delay is real
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--action-deadline-s", type=float, default=1.0,
                   help="actions of a chunk observed longer ago than this are not executed: the arm holds")
    p.add_argument("--action-space", default=None, choices=["joint", "eef"],
                   help="what the checkpoint's actions mean (default: the server's metadata, else joint)")
    cli_args.add_intervention_arguments(p)
    p.add_argument("--max-joint-speed", type=float, default=0.5, help="rad/s")
    p.add_argument("--max-gripper-speed", type=float, default=0.05, help="m/s")
    p.add_argument("--enable-timeout-s", type=float, default=5.0)
    p.add_argument("--no-home", action="store_true", help="start from where the arm is")
    p.add_argument("--dry-run", action="store_true", help="run everything, send no motion command")
    p.add_argument("--estop-key", default=None, help="a key that, typed + Enter, sends the emergency stop")
    p.add_argument("--record", default=None, help="write steps.jsonl and report.json here")


def run(args: argparse.Namespace) -> int:
    """The subcommand: the parsed flags become one PiperRun here, and only that goes further."""
    from cofact_piper.piper_settings import from_args
    from cofact_piper.tasks import instruction_for, task_table

    if args.list_tasks:
        print(task_table())
        return 0
    try:
        instruction = instruction_for(args.task, args.instruction)
    except ValueError as exc:
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        return 2
    if args.rtc_horizon is not None and (args.rtc_horizon < 1 or not args.rtc):
        print(f"cofact-client piper: --rtc-horizon {args.rtc_horizon} needs --rtc and must be >= 1", file=sys.stderr)
        return 2
    try:
        settings = from_args(args)
    except ValueError as exc:  # a bad TLS flag
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        return 2
    return run_piper(settings, instruction)


def run_piper(settings: PiperRun, instruction: str) -> int:
    """Open the arm (a simulated one on a virtual bus with --fake-arm) and run the policy on it."""
    from cofact_piper.arm import ArmError
    from cofact_piper.piper_arm import PiperArm

    fake_arm = None
    if settings.arm.fake:
        from cofact_piper.fake_piper import FakePiper

        fake_arm = FakePiper(settings.arm.can).start()
    try:  # the arm first: without one there is nothing to run the policy on
        arm = PiperArm(settings.arm.can, virtual=settings.arm.virtual)
    except ArmError as exc:
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        if fake_arm:
            fake_arm.stop()
        return 2
    try:
        return _run_with_arm(settings, instruction, arm)
    finally:
        if fake_arm:
            fake_arm.stop()


def unsupported(meta, action_space: str | None) -> str | None:
    """Why this client cannot drive the server's checkpoint (None when it can)."""
    if (action_space or meta.action_space or "joint") != "joint":
        return ("only the joint action space is driven by this client; the eef space needs an inverse-kinematics "
                "step the PiPer SDK does not provide")
    if meta.action_dim < 7:
        return f"the checkpoint's actions have {meta.action_dim} dims; joint control needs 6 joints + gripper"
    if len(meta.image_keys) != 2:
        return (f"the server wants {len(meta.image_keys)} camera images ({', '.join(meta.image_keys)}); the PiPer "
                "client sends two (top, wrist)")
    return None


def policy_or_report(connection: Connection, action_space: str | None, prog: str, arm):
    """(policy, metadata) of a server this client can drive; else None after one line on stderr, with the
    arm and the connection closed (the caller exits 2)."""
    from cofact_client.cli_args import metadata_or_report

    policy = connection.connect_or_report(prog)
    if policy is None:
        arm.close()
        return None
    meta = metadata_or_report(policy, prog)
    problem = None if meta is None else unsupported(meta, action_space)
    if meta is None or problem:
        if problem:
            print(f"{prog}: {problem}", file=sys.stderr)
        arm.close()
        policy.close()
        return None
    return policy, meta


def loop_config(control: Control, meta, instruction: str, cofact: dict):
    from cofact_client.runtime.robot_loop import LoopConfig
    from cofact_client.runtime.safe_robot import WireLayout
    from cofact_piper.piper_robot import CAMERAS

    return LoopConfig(
        instruction=instruction, wire=WireLayout.from_metadata(meta, CAMERAS), hz=control.hz,
        replan_steps=control.replan_steps, max_steps=control.max_steps, dry_run=control.dry_run, cofact=cofact,
        rtc=control.rtc, rtc_horizon=control.rtc_horizon, action_deadline_s=control.action_deadline_s)


def safety_filter(control: Control):
    from cofact_piper.safety import SafetyFilter, SafetyLimits

    return SafetyFilter(SafetyLimits(max_joint_speed=control.max_joint_speed,
                                     max_gripper_speed=control.max_gripper_speed))


def start_arm(settings: ArmSettings, dry_run: bool, arm, loop) -> bool:
    """Bring the arm up (fresh feedback, no error status, enabled unless a dry run) and home it slowly.
    True once it is enabled: from then on every exit must hold it."""
    from cofact_piper.bring_up import bring_up
    from cofact_piper.piper_robot import HOME_TOLERANCE, home_target

    bring_up(arm, settings.can, settings.enable_timeout_s, loop.cfg.feedback_deadline_s, enable=not dry_run)
    if settings.home:
        loop.move_to(home_target(), tolerance=HOME_TOLERANCE)
    return not dry_run


class Stops:
    """SIGINT/SIGTERM stop the loop (the arm then holds); SIGUSR1 and the --estop-key line send the SDK's
    emergency stop. Installed for the run, the previous handlers restored after."""

    def __init__(self, estop_key: str | None, arm, loop):
        self.estop_key, self.arm, self.loop = estop_key, arm, loop
        self.estopped = threading.Event()
        self._previous = {}

    def stop(self, signum=None, frame=None) -> None:  # stop motion and hold; never de-power
        self.loop.stop_requested.set()

    def estop(self, signum=None, frame=None) -> None:
        self.estopped.set()
        self.loop.stop_requested.set()
        self.arm.emergency_stop()

    def __enter__(self) -> Stops:
        self._previous = {s: signal.signal(s, self.stop) for s in (signal.SIGINT, signal.SIGTERM)}
        self._previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, self.estop)
        if self.estop_key:
            def watch_stdin():
                for line in sys.stdin:
                    if line.strip() == self.estop_key:
                        self.estop()
                        return
            threading.Thread(target=watch_stdin, daemon=True).start()
        return self

    def __exit__(self, *exc_info) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def hold_unless_estopped(arm, moving: bool, estopped: bool) -> None:
    """The safety-critical exit: an enabled arm is stopped by holding where it is, never by cutting power
    (after an emergency stop the arm brakes by itself and nothing more is sent)."""
    from cofact_piper.bring_up import hold_on_exit

    if moving and not estopped:
        hold_on_exit(arm)


def _run_with_arm(settings: PiperRun, instruction: str, arm) -> int:
    from cofact_client.runtime.robot import RobotError
    from cofact_piper.cameras import CameraError
    from cofact_piper.piper_robot import piper_loop

    prog = "cofact-client piper"
    opened = policy_or_report(settings.connection, settings.action_space, prog, arm)
    if opened is None:
        return 2
    policy, meta = opened
    try:
        top, wrist = settings.cameras.open()
    except CameraError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        arm.close()
        policy.close()
        return 2
    record_dir, control = settings.record, settings.control
    steps_file = None
    if record_dir:
        record_dir.mkdir(parents=True, exist_ok=True)
        steps_file = (record_dir / "steps.jsonl").open("a")
    loop = piper_loop(arm, top, wrist, policy, loop_config(control, meta, instruction, settings.params),
                      safety_filter(control),
                      recorder=(lambda r: steps_file.write(json.dumps(r) + "\n")) if steps_file else None)
    moving = False
    with Stops(settings.arm.estop_key, arm, loop) as stops:
        try:
            moving = start_arm(settings.arm, control.dry_run, arm, loop)
            print(f"running {instruction!r} at {control.hz:g} Hz for up to {control.max_steps} steps"
                  f"{' (dry run: no motion commands)' if control.dry_run else ''}; Ctrl-C holds and stops",
                  flush=True)
            report = loop.run()
        except RobotError as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return 3
        finally:
            hold_unless_estopped(arm, moving, stops.estopped.is_set())
            if steps_file:
                steps_file.close()
            arm.close()
            policy.close()
    if stops.estopped.is_set():
        report.stopped_by = "emergency stop"
    applied = (loop.broker.last_reply or {}).get("cofact") or {}
    summary = {**vars(report), "instruction": instruction, "dry_run": control.dry_run, "cofact": loop.cfg.cofact,
               "applied": {k: applied[k] for k in ("mode", "gamma", "beta") if k in applied} or None}
    print(json.dumps(summary, indent=2))
    if record_dir:
        (record_dir / "report.json").write_text(json.dumps(summary, indent=2))
    return 0
