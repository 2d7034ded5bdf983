"""The PiPer's safety limits, as the robot loop's SafetyFilter (cofact_client.runtime.robot). Pure numpy: every
command goes through it.

- targets are clamped into the joint limits (with a margin) and the gripper range;
- each step moves at most max_joint_speed * dt per joint and max_gripper_speed * dt for the gripper,
  measured from the previous command (or from the measured position after a hold or at start);
- a target that is not finite is not followed: the command stays where the arm is.
Only joint-space actions reach the arm: a checkpoint with end-effector actions is refused before the loop starts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cofact_client.runtime.robot import SafeTarget
from cofact_piper.arm import GRIPPER_RANGE, JOINT_LIMITS, N_JOINTS


@dataclass(frozen=True)
class SafetyLimits:
    joint_limits: np.ndarray = field(default_factory=lambda: JOINT_LIMITS.copy())
    joint_margin: float = 0.02  # rad kept away from the hard limits
    gripper_range: tuple[float, float] = GRIPPER_RANGE
    max_joint_speed: float = 0.5  # rad/s, conservative: about 30 deg/s
    max_gripper_speed: float = 0.05  # m/s

    @property
    def joint_low(self) -> np.ndarray:
        return self.joint_limits[:, 0] + self.joint_margin

    @property
    def joint_high(self) -> np.ndarray:
        return self.joint_limits[:, 1] - self.joint_margin


@dataclass(frozen=True)
class SafeCommand:
    joints: np.ndarray
    gripper: float
    limited: bool  # the target was clamped, rate-limited or rejected


class SafetyFilter:
    def __init__(self, limits: SafetyLimits | None = None):
        self.limits = limits or SafetyLimits()
        self._last: SafeCommand | None = None

    def reanchor(self) -> None:
        """Forget the previous command: the next one is measured from the arm's position (after a hold)."""
        self._last = None

    def limit(self, target: np.ndarray, measured: np.ndarray, dt: float) -> SafeTarget:
        """The robot loop's view: an action and a position are six joints (rad) then the gripper (m)."""
        target = np.asarray(target, dtype=np.float64)
        gripper = float(target[N_JOINTS]) if target.shape == (N_JOINTS + 1,) else float("nan")
        cmd = self.joint_command(target[:N_JOINTS], gripper, measured[:N_JOINTS], float(measured[N_JOINTS]), dt)
        return SafeTarget(np.append(cmd.joints, cmd.gripper), cmd.limited)

    def joint_command(self, target_joints: np.ndarray, target_gripper: float, measured_joints: np.ndarray,
                      measured_gripper: float, dt: float) -> SafeCommand:
        lim = self.limits
        ref_j = self._last.joints if self._last is not None else np.asarray(measured_joints, dtype=np.float64)
        ref_g = self._last.gripper if self._last is not None else float(measured_gripper)
        ref_j = np.clip(ref_j, lim.joint_low, lim.joint_high)
        ref_g = float(np.clip(ref_g, *lim.gripper_range))
        target = np.asarray(target_joints, dtype=np.float64)
        limited = False
        if target.shape != ref_j.shape or not np.isfinite(target).all():
            target, limited = ref_j, True
        if not np.isfinite(target_gripper):
            target_gripper, limited = ref_g, True
        clamped = np.clip(target, lim.joint_low, lim.joint_high)
        step = np.clip(clamped - ref_j, -lim.max_joint_speed * dt, lim.max_joint_speed * dt)
        joints = np.clip(ref_j + step, lim.joint_low, lim.joint_high)
        g_clamped = float(np.clip(target_gripper, *lim.gripper_range))
        g_step = float(np.clip(g_clamped - ref_g, -lim.max_gripper_speed * dt, lim.max_gripper_speed * dt))
        gripper = float(np.clip(ref_g + g_step, *lim.gripper_range))
        limited = limited or not np.allclose(joints, target) or not np.isclose(gripper, target_gripper)
        self._last = SafeCommand(joints, gripper, limited)
        return self._last
