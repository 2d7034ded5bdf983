"""A PiPer run's settings, parsed once from the command line into frozen dataclasses: the connection, the arm, the
cameras, the control loop and, for `piper trials`, the series. Everything below the two commands (the loop's config,
the safety filter, bring-up, the trial runner) reads these, never the parsed flags."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cofact_client.connection_settings import Connection, connection_from_args


@dataclass(frozen=True)
class ArmSettings:
    can: str = "can0"  # the arm's CAN interface
    virtual: bool = False  # python-can's virtual bus (--virtual-can, implied by --fake-arm)
    fake: bool = False  # a simulated PiPer plays the arm on that bus
    enable_timeout_s: float = 5.0
    home: bool = True  # False: --no-home, start from where the arm is
    estop_key: str | None = None  # a line that, typed + Enter, sends the emergency stop


@dataclass(frozen=True)
class CameraSettings:
    fake: bool = False  # synthetic frames
    top: str | None = None  # RealSense serials
    wrist: str | None = None
    playback: tuple[str, str] | None = None  # recorded frames (top.npz, wrist.npz)

    def open(self):
        """(top, wrist) cameras (CameraError when a RealSense cannot be opened)."""
        from cofact_piper.cameras import RecordedCamera, SyntheticCamera, open_cameras

        if self.fake:
            return SyntheticCamera("fake-top", seed=0), SyntheticCamera("fake-wrist", seed=1, view="wrist")
        if self.playback:
            return RecordedCamera(self.playback[0], "top"), RecordedCamera(self.playback[1], "wrist")
        return open_cameras(self.top, self.wrist)


@dataclass(frozen=True)
class Control:
    hz: float = 10.0
    replan_steps: int = 5
    max_steps: int = 600
    action_deadline_s: float = 1.0
    rtc: bool = False
    rtc_horizon: int | None = None
    max_joint_speed: float = 0.5  # rad/s
    max_gripper_speed: float = 0.05  # m/s
    dry_run: bool = False  # run everything, send no motion command


@dataclass(frozen=True)
class PiperRun:
    connection: Connection = Connection(wait_s=30.0)
    arm: ArmSettings = ArmSettings()
    cameras: CameraSettings = CameraSettings()
    control: Control = Control()
    cofact: tuple[tuple[str, Any], ...] = ()  # the parameters each request asks for (mode, gamma, beta)
    gamma: float | None = None  # as given: the trials' modes take their strengths from these
    beta: float | None = None
    action_space: str | None = None
    record: Path | None = None

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.cofact)


@dataclass(frozen=True)
class TrialSeries:
    run: PiperRun
    tasks: tuple[str, ...]
    conditions: tuple[str, ...]
    modes: tuple[str, ...]
    out: Path
    trials: int = 100  # per task x condition x mode
    seed: int = 0  # seeds the trial order
    instruction: str | None = None  # free text instead of each task's


def from_args(args: argparse.Namespace) -> PiperRun:
    """The run the parsed `cofact-client piper` command line describes (ValueError names a bad TLS flag)."""
    from cofact_client.cli_args import cofact_overrides

    arm = ArmSettings(args.can, args.virtual_can or args.fake_arm, args.fake_arm, args.enable_timeout_s,
                      not args.no_home, args.estop_key)
    cameras = CameraSettings(args.fake_cameras, args.top_camera, args.wrist_camera,
                             tuple(args.camera_playback) if args.camera_playback else None)
    control = Control(args.hz, args.replan_steps, args.max_steps, args.action_deadline_s, args.rtc, args.rtc_horizon,
                      args.max_joint_speed, args.max_gripper_speed, args.dry_run)
    return PiperRun(connection_from_args(args), arm, cameras, control, tuple(cofact_overrides(args).items()),
                    args.gamma, args.beta, args.action_space, Path(args.record) if args.record else None)


def trials_from_args(args: argparse.Namespace) -> TrialSeries:
    """The series the parsed `cofact-client piper trials` command line describes (lists split at commas)."""

    def split(text: str | None) -> tuple[str, ...]:
        return tuple(part.strip() for part in (text or "").split(",") if part.strip())

    return TrialSeries(from_args(args), split(args.task), split(args.conditions), split(args.modes), Path(args.out),
                       args.trials, args.seed, args.instruction)
