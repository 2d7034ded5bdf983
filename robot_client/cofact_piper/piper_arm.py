"""The AgileX PiPer arm through piper_sdk's C_PiperInterface_V2 (CAN), as the control loop's Arm."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from piper_sdk import C_PiperInterface_V2

from cofact_piper.arm import N_JOINTS, ArmError, ArmState, MissingCanInterface

MILLIDEG_PER_RAD = math.degrees(1.0) * 1000.0  # the SDK's joint unit is 0.001 degree
MICROMETRE_PER_M = 1e6  # the SDK's gripper unit is 0.001 mm
INT32_MAX = 2**31 - 1
ENABLE_RETRY_S = 0.05
CTRL_MODE_CAN = 0x01
MOVE_MODE_JOINT = 0x01  # MOVE J
POSITION_VELOCITY_MODE = 0x00  # not MIT
GRIPPER_ENABLE = 0x01
EMERGENCY_STOP = 0x01  # 0x02 would be "resume", which on the PiPer de-powers the arm


class PiperArm:
    """One PiPer on one CAN port.

    state().error_code packs the 0x2A1 status frame: (arm_status << 16) | err_code, where arm_status is
    the arm's state enum (0 normal, 1 emergency stop, ...) and err_code its 16-bit joint fault bitmask
    (communication bits 0-5, angle-limit bits 8-13). 0 means normal.
    """

    def __init__(self, can_name: str = "can0", virtual: bool = False, speed_percent: int = 30,
                 gripper_effort: int = 1000):
        if not 0 <= speed_percent <= 100:
            raise ValueError(f"speed_percent must be in 0..100, got {speed_percent}")
        if not 0 <= gripper_effort <= 5000:
            raise ValueError(f"gripper_effort must be in 0..5000 (0.001 N·m), got {gripper_effort}")
        self.can_name = can_name
        self.speed_percent = int(speed_percent)
        self.gripper_effort = int(gripper_effort)
        self._last_can_stamp = 0.0
        self._last_stamp = 0.0
        if not virtual and not Path("/sys/class/net", can_name).exists():  # else the SDK logs its own line, then raises
            raise MissingCanInterface(can_name, f"PiPer on {can_name}: no such CAN interface (see `ip link`; "
                                      "--fake-arm drives a simulated arm instead)")
        try:
            if virtual:
                # The SDK is a singleton per CAN name: a second PiperArm on the same name reuses its bus object.
                self._sdk = C_PiperInterface_V2(can_name, judge_flag=False, can_auto_init=False)
                if self._sdk.GetCanBus() is None:
                    # judge_flag=False: the check reads /sys/class/net, which a python-can virtual bus lacks.
                    self._sdk.CreateCanBus(can_name, bustype="virtual", judge_flag=False)
                    self._share_one_virtual_bus(self._sdk.GetCanBus())
            else:
                self._sdk = C_PiperInterface_V2(can_name)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            reason = exc.__context__ or exc  # the SDK re-raises its port check's error as a bare ConnectionError
            raise ArmError(f"PiPer on {can_name}: cannot open the CAN port: {reason}") from exc

    def connect(self) -> None:
        can_bus = self._sdk.GetCanBus()
        if not self._sdk.get_connect_status() and can_bus is not None and getattr(can_bus, "recv_bus", None):
            can_bus.Close()  # frames queued while nothing read the port (waiting for a server) are stale
        self._sdk.ConnectPort()  # opens the bus if closed, starts the SDK's reader and monitor threads
        can_bus = self._sdk.GetCanBus()
        if can_bus is None or getattr(can_bus, "recv_bus", None) is None:
            raise ArmError(f"PiPer on {self.can_name}: the CAN bus did not open")

    def state(self) -> ArmState:
        joint_msgs = self._sdk.GetArmJointMsgs()
        js = joint_msgs.joint_state
        joints = np.array([js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6],
                          dtype=np.float64) / MILLIDEG_PER_RAD
        gripper = self._sdk.GetArmGripperMsgs().gripper_state.grippers_angle / MICROMETRE_PER_M
        status = self._sdk.GetArmStatus().arm_status
        return ArmState(joints=joints, gripper=float(gripper), stamp=self._to_monotonic(joint_msgs.time_stamp),
                        ok=bool(self._sdk.isOk()), enabled=self._all_enabled(),
                        error_code=(int(status.arm_status) << 16) | int(status.err_code))

    def enable(self, timeout_s: float) -> None:
        self._require_connected()
        deadline = time.monotonic() + timeout_s
        while True:
            if self._all_enabled():
                return
            if time.monotonic() >= deadline:
                raise ArmError(f"PiPer on {self.can_name}: joints did not report enabled within {timeout_s:g} s "
                               f"(per joint: {self._sdk.GetArmEnableStatus()}, CAN ok: {self._sdk.isOk()})")
            self._sdk.EnableArm(7)  # 7: all six joint motors
            time.sleep(ENABLE_RETRY_S)

    def command(self, joints: np.ndarray, gripper: float) -> None:
        self._require_connected()
        joints = np.asarray(joints, dtype=np.float64)
        if joints.shape != (N_JOINTS,):
            raise ArmError(f"command needs {N_JOINTS} joint targets, got shape {joints.shape}")
        if not np.all(np.isfinite(joints)) or not math.isfinite(gripper):
            raise ArmError(f"refusing a non-finite command: joints={joints.tolist()}, gripper={gripper}")
        self._send_joints(joints)
        self._send_gripper(float(gripper))

    def hold(self) -> None:
        self._require_connected()
        joint_msgs = self._sdk.GetArmJointMsgs()
        if joint_msgs.time_stamp == 0:  # no feedback yet: the zeros are not a position, commanding them would move
            raise ArmError(f"PiPer on {self.can_name}: cannot hold, no joint feedback has arrived")
        measured = self.state()
        self._send_joints(measured.joints)
        if self._sdk.GetArmGripperMsgs().time_stamp != 0:
            self._send_gripper(measured.gripper)

    def emergency_stop(self) -> None:
        self._sdk.EmergencyStop(EMERGENCY_STOP)

    def close(self) -> None:
        self._sdk.DisconnectPort()  # stops the SDK's threads and closes the port, but only once connected
        can_bus = self._sdk.GetCanBus()
        if can_bus is not None and getattr(can_bus, "recv_bus", None) is not None:
            can_bus.Close()  # opened in __init__ and never connected (an early exit): close it too

    def _send_joints(self, joints: np.ndarray) -> None:
        millideg = [round(float(j) * MILLIDEG_PER_RAD) for j in joints]
        if any(abs(v) > INT32_MAX for v in millideg):
            raise ArmError(f"joint targets {joints.tolist()} rad do not fit the CAN frame's int32")
        self._sdk.MotionCtrl_2(CTRL_MODE_CAN, MOVE_MODE_JOINT, self.speed_percent, POSITION_VELOCITY_MODE)
        self._sdk.JointCtrl(*millideg)

    def _send_gripper(self, gripper: float) -> None:
        micrometre = round(gripper * MICROMETRE_PER_M)
        if abs(micrometre) > INT32_MAX:
            raise ArmError(f"gripper target {gripper} m does not fit the CAN frame's int32")
        self._sdk.GripperCtrl(micrometre, self.gripper_effort, GRIPPER_ENABLE, 0)

    def _all_enabled(self) -> bool:
        return all(self._sdk.GetArmEnableStatus())

    def _require_connected(self) -> None:
        if not self._sdk.get_connect_status():
            raise ArmError(f"PiPer on {self.can_name}: not connected (call connect() first)")

    @staticmethod
    def _share_one_virtual_bus(can_bus) -> None:
        """Send and receive on one VirtualBus, the SDK's own Windows/macOS path.

        With its Linux default of two buses, the reader would receive our own commands (keeping isOk() True
        while the arm is silent) and the never-read send bus would queue every feedback frame forever.
        """
        if getattr(can_bus, "_share_bus_between_rx_tx", True):
            return
        can_bus.Close()
        can_bus._share_bus_between_rx_tx = True  # noqa: SLF001  (the SDK's own switch, not exposed)
        can_bus.Init()

    def _to_monotonic(self, can_stamp: float) -> float:
        """CAN frames carry wall-clock receive times; the control loop compares against time.monotonic()."""
        if can_stamp == 0:
            return 0.0
        if can_stamp != self._last_can_stamp:  # convert each frame once, so an unchanged frame keeps its stamp
            now_mono = time.monotonic()
            self._last_can_stamp = can_stamp
            self._last_stamp = now_mono - min(max(time.time() - can_stamp, 0.0), now_mono)
        return self._last_stamp
