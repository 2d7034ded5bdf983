"""The PiPer as the robot loop's RobotEnvironment (cofact_client.runtime.robot): its arm and cameras read each tick,
an action executed as six joint targets (rad) then the gripper stroke (m). The loop itself, its watchdog and
report are the client runtime's (cofact_client.runtime.robot_loop); the PiPer brings this driver, its safety
limits (safety.py) and its tasks (tasks.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import numpy as np

from cofact_client.runtime.robot import RobotReading, SafetyFilter, move_slowly
from cofact_client.runtime.robot_loop import LoopConfig, RobotLoop
from cofact_piper.arm import N_JOINTS, Arm
from cofact_piper.cameras import Camera
from cofact_piper.safety import SafetyFilter as PiperSafety
from cofact_piper.tasks import HOME_POSE

CAMERAS = ("top", "wrist")  # the order a request sends them: the server's image keys, first to last
HOME_TOLERANCE = np.array([0.01] * N_JOINTS + [0.002])  # rad per joint, m for the gripper


def home_target() -> np.ndarray:
    return np.append(HOME_POSE[0], HOME_POSE[1])


class PiperRobot:
    action_dims = N_JOINTS + 1  # six joints, then the gripper
    motion_dims = N_JOINTS  # the smoothness figures measure the joint targets

    def __init__(self, arm: Arm, cameras: Mapping[str, Camera] | None = None):
        self.arm, self.camera_by_name = arm, dict(cameras or {})
        self.cameras = tuple(self.camera_by_name)

    def read(self) -> RobotReading:
        state = self.arm.state()
        position = np.append(state.joints, state.gripper)
        return RobotReading(position, position, state.stamp, state.ok)

    def images(self) -> dict[str, np.ndarray]:
        return {name: cam.read() for name, cam in self.camera_by_name.items()}

    def command(self, target: np.ndarray) -> None:
        self.arm.command(target[:N_JOINTS], float(target[N_JOINTS]))

    def hold(self) -> None:
        self.arm.hold()


def home(arm: Arm, safety: SafetyFilter, hz: float, feedback_deadline_s: float = 0.25) -> None:
    """Move the arm slowly to the tasks' home pose through `safety` (no cameras read)."""
    move_slowly(PiperRobot(arm), safety, home_target(), hz, feedback_deadline_s=feedback_deadline_s,
                tolerance=HOME_TOLERANCE)


def piper_steps(recorder: Callable[[dict], None]) -> Callable[[dict], None]:
    """The loop's step records in the PiPer's fields: joints (rad) and gripper (m), measured and commanded."""
    def record(r: dict) -> None:
        recorder({"step": r["step"], "t": r["t"], "joints": r["state"][:N_JOINTS], "gripper": r["state"][N_JOINTS],
                  "action": r["action"], "command": r["command"][:N_JOINTS], "command_gripper": r["command"][N_JOINTS]})
    return record


def piper_loop(arm: Arm, top: Camera, wrist: Camera, policy, cfg: LoopConfig, safety: SafetyFilter | None = None,
               recorder: Callable[[dict], None] | None = None, clock: Callable[[], float] = time.monotonic,
               sleep: Callable[[float], None] = time.sleep) -> RobotLoop:
    """The PiPer's loop: both cameras and the arm, behind its safety limits, on the robot loop."""
    return RobotLoop(PiperRobot(arm, dict(zip(CAMERAS, (top, wrist), strict=True))), safety or PiperSafety(), policy,
                     cfg, piper_steps(recorder) if recorder else None, clock, sleep)
