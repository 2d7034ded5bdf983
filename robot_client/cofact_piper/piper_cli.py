"""`cofact-client piper`: run a served policy on an AgileX PiPer with two RealSense cameras."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("piper", help="drive an AgileX PiPer with two RealSense cameras", description=__doc__)
    add_arguments(p)
    p.set_defaults(run=run)
    return p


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
    from cofact_piper.arm import ArmError
    from cofact_piper.piper_arm import PiperArm

    fake_arm = None
    if args.fake_arm:
        from cofact_piper.fake_piper import FakePiper

        fake_arm = FakePiper(args.can).start()
    try:  # the arm first: without one there is nothing to run the policy on
        arm = PiperArm(args.can, virtual=args.virtual_can or args.fake_arm)
    except ArmError as exc:
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        if fake_arm:
            fake_arm.stop()
        return 2
    try:
        return _run_with_arm(args, instruction, arm)
    finally:
        if fake_arm:
            fake_arm.stop()


def _cameras(args: argparse.Namespace):
    from cofact_piper.cameras import RecordedCamera, open_cameras

    if args.fake_cameras:
        rng = np.random.default_rng(0)
        return tuple(RecordedCamera(rng.integers(0, 256, (4, 480, 640, 3), dtype=np.uint8), f"fake-{name}")
                     for name in ("top", "wrist"))
    if args.camera_playback:
        return RecordedCamera(args.camera_playback[0], "top"), RecordedCamera(args.camera_playback[1], "wrist")
    return open_cameras(args.top_camera, args.wrist_camera)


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


def _run_with_arm(args: argparse.Namespace, instruction: str, arm) -> int:
    from cofact_client.cli_args import cofact_overrides, connect_or_report, metadata_or_report
    from cofact_piper.arm import ArmError
    from cofact_piper.cameras import CameraError
    from cofact_piper.control_loop import ControlLoop, LoopConfig
    from cofact_piper.safety import SafetyFilter, SafetyLimits
    from cofact_piper.tasks import HOME_POSE

    prog = "cofact-client piper"
    policy = connect_or_report(args, prog)
    if policy is None:
        arm.close()
        return 2
    meta = metadata_or_report(policy, prog)
    problem = None if meta is None else unsupported(meta, args.action_space)
    if meta is None or problem:
        if problem:
            print(f"{prog}: {problem}", file=sys.stderr)
        arm.close()
        policy.close()
        return 2
    top_key, wrist_key = meta.image_keys
    cfg = LoopConfig(
        instruction=instruction, hz=args.hz, replan_steps=args.replan_steps, max_steps=args.max_steps,
        dry_run=args.dry_run, image_size=int(meta.image_resolution[0]), state_dim=meta.state_dim,
        wire_keys={"top": top_key, "wrist": wrist_key, "state": meta.state_key, "prompt": meta.prompt_key},
        cofact=cofact_overrides(args), rtc=args.rtc, rtc_horizon=args.rtc_horizon)
    try:
        top, wrist = _cameras(args)
    except CameraError as exc:
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        arm.close()
        policy.close()
        return 2

    limits = SafetyLimits(max_joint_speed=args.max_joint_speed, max_gripper_speed=args.max_gripper_speed)
    record_dir = Path(args.record) if args.record else None
    steps_file = None
    if record_dir:
        record_dir.mkdir(parents=True, exist_ok=True)
        steps_file = (record_dir / "steps.jsonl").open("a")
    loop = ControlLoop(arm, top, wrist, policy, cfg, SafetyFilter(limits),
                       recorder=(lambda r: steps_file.write(json.dumps(r) + "\n")) if steps_file else None)
    estopped = threading.Event()
    moving = threading.Event()  # set once the arm is enabled: from then on, stopping means holding

    def stop(signum, frame):  # stop motion and hold; never de-power
        loop.stop_requested.set()

    def estop(signum=None, frame=None):
        estopped.set()
        loop.stop_requested.set()
        arm.emergency_stop()

    previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, estop)
    if args.estop_key:
        def watch_stdin():
            for line in sys.stdin:
                if line.strip() == args.estop_key:
                    estop()
                    return
        threading.Thread(target=watch_stdin, daemon=True).start()
    try:
        arm.connect()
        deadline = time.monotonic() + args.enable_timeout_s
        while not loop.feedback_fresh(arm.state(), time.monotonic()):
            if time.monotonic() > deadline:
                raise ArmError(f"no feedback from the arm on {args.can} within {args.enable_timeout_s:g} s")
            time.sleep(0.02)
        state = arm.state()
        if state.error_code:
            raise ArmError(f"the arm reports error status {state.error_code:#x}; clear it before starting")
        if not args.dry_run:
            arm.enable(args.enable_timeout_s)
            moving.set()
        if not args.no_home:
            loop.move_to(np.array(HOME_POSE[0]), HOME_POSE[1])
        print(f"running {instruction!r} at {args.hz:g} Hz for up to {args.max_steps} steps"
              f"{' (dry run: no motion commands)' if args.dry_run else ''}; Ctrl-C holds and stops", flush=True)
        report = loop.run()
    except ArmError as exc:
        print(f"cofact-client piper: {exc}", file=sys.stderr)
        return 3
    finally:
        if moving.is_set() and not estopped.is_set():
            try:
                arm.hold()  # stopping = holding position, not cutting power
            except ArmError:  # no feedback to hold at: the arm keeps its last target by itself
                pass
        for s, handler in previous.items():
            signal.signal(s, handler)
        if steps_file:
            steps_file.close()
        arm.close()
        policy.close()
    if estopped.is_set():
        report.stopped_by = "emergency stop"
    summary = {**vars(report), "instruction": instruction, "dry_run": args.dry_run}
    print(json.dumps(summary, indent=2))
    if record_dir:
        (record_dir / "report.json").write_text(json.dumps(summary, indent=2))
    return 0
