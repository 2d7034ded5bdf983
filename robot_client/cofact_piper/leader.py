"""The PiPer's teaching (leader) arm, read over CAN: in leader/follower mode it puts its joint and gripper
commands on the bus (0x155-0x157, 0x159), which piper-sdk decodes (GetArmJointCtrl, GetArmGripperCtrl)."""

from __future__ import annotations

import time

import numpy as np

from cofact_piper.arm import N_JOINTS, ArmError
from cofact_piper.piper_arm import MICROMETRE_PER_M, MILLIDEG_PER_RAD, PiperArm


class PiperLeader:
    """The leader arm on its own CAN port (a second adapter): joints in rad, gripper stroke in m."""

    def __init__(self, can_name: str = "can1", virtual: bool = False):
        self._port = PiperArm(can_name, virtual=virtual)  # the same port handling; nothing is ever commanded
        self.can_name = can_name

    def connect(self, timeout_s: float = 2.0) -> None:
        self._port.connect()
        deadline = time.monotonic() + timeout_s
        while self._port._sdk.GetArmJointCtrl().time_stamp == 0:  # noqa: SLF001
            if time.monotonic() > deadline:
                self.close()
                raise ArmError(f"no leader arm on {self.can_name}: no joint commands on the bus within "
                               f"{timeout_s:g} s (is the teaching arm powered and in leader mode?)")
            time.sleep(0.02)

    def read(self) -> tuple[np.ndarray, float]:
        sdk = self._port._sdk  # noqa: SLF001
        jc = sdk.GetArmJointCtrl().joint_ctrl
        joints = np.array([jc.joint_1, jc.joint_2, jc.joint_3, jc.joint_4, jc.joint_5, jc.joint_6],
                          dtype=np.float64) / MILLIDEG_PER_RAD
        gripper = sdk.GetArmGripperCtrl().gripper_ctrl.grippers_angle / MICROMETRE_PER_M
        assert joints.shape == (N_JOINTS,)
        return joints, float(gripper)

    def close(self) -> None:
        self._port.close()
