"""The arm as the control loop sees it: joint positions in radians, gripper stroke in metres."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cofact_client.runtime.robot import RobotError

N_JOINTS = 6
# PiPer joint limits (rad), from AgileX's documentation.
JOINT_LIMITS = np.array([[-2.618, 2.618], [0.0, 3.14], [-2.967, 0.0], [-1.745, 1.745], [-1.22, 1.22],
                         [-2.094, 2.094]])
GRIPPER_RANGE = (0.0, 0.07)  # stroke, m


class ArmError(RobotError):
    """The arm cannot be used as asked (no feedback, enable timed out, error status)."""


class MissingCanInterface(ArmError):
    """The CAN interface an arm is on does not exist on this machine."""

    def __init__(self, can_name: str, message: str):
        super().__init__(message)
        self.can_name = can_name


@dataclass(frozen=True)
class ArmState:
    joints: np.ndarray  # [6] rad
    gripper: float  # stroke, m
    stamp: float  # time.monotonic() when the newest joint feedback arrived (0 before any)
    ok: bool  # CAN traffic alive
    enabled: bool  # all joint drivers enabled
    error_code: int  # 0: no error reported by the arm


class Arm(Protocol):
    def connect(self) -> None: ...

    def enable(self, timeout_s: float) -> None:
        """Enable all joints; raises ArmError when they do not report enabled within timeout_s."""

    def state(self) -> ArmState: ...

    def command(self, joints: np.ndarray, gripper: float) -> None:
        """Send one joint-position target (rad) and gripper stroke (m). No clamping here: the safety layer does it."""

    def hold(self) -> None:
        """Keep the arm where it is: command the measured position. Never de-powers the arm."""

    def emergency_stop(self) -> None:
        """The SDK's emergency stop (the arm brakes in place)."""

    def close(self) -> None: ...
