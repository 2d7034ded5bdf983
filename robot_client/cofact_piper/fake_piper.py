"""A simulated AgileX PiPer on a python-can ``virtual`` bus, speaking the arm's CAN protocol (V2).

It decodes the command frames piper_sdk sends and publishes the feedback frames the SDK decodes, byte for
byte, with its own encoder (not the SDK's), so tests run the real SDK code path against an independent
reading of the protocol. All multi-byte fields are big-endian.
"""

from __future__ import annotations

import math
import struct
import threading
import time

import can
import numpy as np

from cofact_piper.arm import JOINT_LIMITS, N_JOINTS

# Commands (host -> arm)
MOTION_CTRL_1 = 0x150  # u8 emergency stop: 0x01 stop, 0x02 resume (which resets and de-powers); u8 track; u8 teach
MOTION_CTRL_2 = 0x151  # u8 ctrl mode (0x01 CAN), u8 move mode (0x01 MOVE J), u8 speed %, u8 MIT mode
JOINT_CTRL = (0x155, 0x156, 0x157)  # i32, i32: joints 1&2, 3&4, 5&6 in 0.001 deg
GRIPPER_CTRL = 0x159  # i32 stroke 0.001 mm, u16 effort 0.001 N·m, u8 code (0x01/0x03 enable), u8 set-zero
MOTOR_ENABLE = 0x471  # u8 motor (1-6, 7 or 0xFF all), u8 flag (0x01 disable, 0x02 enable)
# Feedback (arm -> host)
STATUS_FEEDBACK = 0x2A1  # u8 ctrl mode, u8 arm status, u8 mode, u8 teach, u8 motion, u8 trajectory, u16 err code
JOINT_FEEDBACK = (0x2A5, 0x2A6, 0x2A7)  # i32, i32 in 0.001 deg
GRIPPER_FEEDBACK = 0x2A8  # i32 stroke 0.001 mm, i16 effort 0.001 N·m, u8 status, u8 reserved
LOW_SPEED_FEEDBACK = tuple(range(0x261, 0x267))  # per joint: u16 0.1 V, i16 °C, i8 °C, u8 status, u16 0.001 A

ARM_STATUS_NORMAL = 0x00
ARM_STATUS_EMERGENCY_STOP = 0x01
DRIVER_ENABLED_BIT = 0x40  # bit 6 of a driver's (and the gripper's) status byte
CTRL_MODE_CAN = 0x01
MOVE_MODE_JOINT = 0x01
DEFAULT_POSE = (0.0, 0.5, -0.5, 0.0, 0.0, 0.0)  # rad, inside JOINT_LIMITS
GRIPPER_SPEED = 0.1  # m/s
REACHED_TOLERANCE = 1e-4  # rad
SUPPLY_DECIVOLT = 240
DRIVER_CELSIUS = 30


def _millideg(rad: float) -> int:
    return round(math.degrees(rad) * 1000)


def _rad(millideg: int) -> float:
    return math.radians(millideg / 1000)


class VirtualBusDevice:
    """A device that answers on python-can's virtual bus from a thread of its own: start, stop, a context manager.
    Subclasses set `channel` and `thread_name` and implement `_run` (until `_stop` is set)."""

    channel: str
    thread_name: str

    def _init_bus(self) -> None:
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self):
        if self._thread is None:
            self._bus = can.Bus(channel=self.channel, interface="virtual")
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"{self.thread_name}-{self.channel}", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        self._bus.shutdown()
        self._bus = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    def _run(self) -> None:
        raise NotImplementedError


class FakePiper(VirtualBusDevice):
    """The arm's side of the bus: one background thread reads commands, moves the joints, publishes feedback.

    Joints move toward the last joint target (at most max_joint_speed rad/s) only while all six are enabled,
    the arm is not emergency-stopped, and the last 0x151 selected CAN control in MOVE J, as on the real arm.
    """

    thread_name = "fake-piper"

    def __init__(self, channel: str, feedback_hz: float = 200.0, max_joint_speed: float = 3.0,
                 initial_joints=None, error_code: int = 0, initial_gripper: float = 0.0):
        joints = np.array(DEFAULT_POSE if initial_joints is None else initial_joints, dtype=np.float64)
        if joints.shape != (N_JOINTS,):
            raise ValueError(f"initial_joints needs {N_JOINTS} values, got shape {joints.shape}")
        if np.any(joints < JOINT_LIMITS[:, 0]) or np.any(joints > JOINT_LIMITS[:, 1]):
            raise ValueError(f"initial_joints {joints.tolist()} outside the PiPer's joint limits")
        self.channel = channel
        self.feedback_period = 1.0 / feedback_hz
        self.max_joint_speed = max_joint_speed
        self._lock = threading.Lock()
        self._joints = joints
        self._joint_target = joints.copy()
        self._received_target = joints.copy()  # filled frame by frame from 0x155..0x157
        self._gripper = float(initial_gripper)
        self._gripper_target = float(initial_gripper)
        self._gripper_enabled = False
        self._joint_enabled = np.zeros(N_JOINTS, dtype=bool)
        self._ctrl_mode = 0x00  # standby until a 0x151 says otherwise
        self._move_mode = 0x00
        self._error_code = 0
        self.set_error(error_code)
        self._feedback_paused = False
        self.estopped = False
        self.disable_count = 0
        self.joint_targets: list[tuple[float, np.ndarray]] = []
        self.gripper_targets: list[tuple[float, float]] = []
        self.motion_frames = 0
        self._init_bus()

    # ------------------------------------------------------------------ what tests read and set
    @property
    def joints(self) -> np.ndarray:
        with self._lock:
            return self._joints.copy()

    @property
    def gripper(self) -> float:
        with self._lock:
            return self._gripper

    @property
    def enabled(self) -> bool:
        with self._lock:
            return bool(self._joint_enabled.all())

    def pause_feedback(self, paused: bool) -> None:
        """Stop (or resume) publishing feedback, as when the arm's CAN traffic stops."""
        with self._lock:
            self._feedback_paused = paused

    def set_error(self, code: int) -> None:
        """The 16-bit fault bitmask the status frame reports (bits 0-5 joint comms, 8-13 joint angle limits)."""
        if not 0 <= code <= 0xFFFF:
            raise ValueError(f"error code must fit 16 bits, got {code}")
        with self._lock:
            self._error_code = code

    # ------------------------------------------------------------------ the arm's loop
    def _run(self) -> None:
        next_publish = last_step = time.monotonic()
        while not self._stop.is_set():
            frame = self._bus.recv(timeout=max(0.0, next_publish - time.monotonic()))
            if frame is not None:
                self._handle(frame)
            now = time.monotonic()
            if now >= next_publish:
                self._step(now - last_step)
                last_step = now
                self._publish()
                next_publish = max(next_publish + self.feedback_period, now)  # never burst to catch up

    def _handle(self, frame: can.Message) -> None:
        data = bytes(frame.data).ljust(8, b"\0")
        now = time.monotonic()
        with self._lock:
            if frame.arbitration_id in JOINT_CTRL:
                pair = JOINT_CTRL.index(frame.arbitration_id)
                first, second = struct.unpack(">ii", data)
                self._received_target[2 * pair:2 * pair + 2] = (_rad(first), _rad(second))
                if frame.arbitration_id == JOINT_CTRL[-1]:  # the SDK sends 1&2, 3&4, 5&6 in order
                    self._joint_target = self._received_target.copy()
                    self.joint_targets.append((now, self._joint_target.copy()))
                self.motion_frames += 1
            elif frame.arbitration_id == GRIPPER_CTRL:
                stroke, _effort, code, _set_zero = struct.unpack(">iHBB", data)
                self._gripper_target = stroke / 1e6
                self.gripper_targets.append((now, self._gripper_target))
                self._gripper_enabled = code in (0x01, 0x03)
                if not self._gripper_enabled:
                    self.disable_count += 1
                self.motion_frames += 1
            elif frame.arbitration_id == MOTION_CTRL_2:
                self._ctrl_mode, self._move_mode = data[0], data[1]
                self.motion_frames += 1
            elif frame.arbitration_id == MOTION_CTRL_1:
                if data[0] == 0x01:
                    self.estopped = True
                elif data[0] == 0x02:  # "resume" resets the arm: it loses power and falls
                    self.estopped = False
                    self._joint_enabled[:] = False
                    self.disable_count += 1
                self.motion_frames += 1
            elif frame.arbitration_id == MOTOR_ENABLE:
                motor, flag = data[0], data[1]
                if motor in (7, 0xFF):
                    selected = slice(None)
                elif 1 <= motor <= N_JOINTS:
                    selected = slice(motor - 1, motor)
                else:
                    return
                if flag == 0x02:
                    self._joint_enabled[selected] = True
                elif flag == 0x01:
                    self._joint_enabled[selected] = False
                    self.disable_count += 1

    def _step(self, dt: float) -> None:
        with self._lock:
            movable = (self._joint_enabled.all() and not self.estopped and self._ctrl_mode == CTRL_MODE_CAN
                       and self._move_mode == MOVE_MODE_JOINT)
            if movable:
                max_step = self.max_joint_speed * dt
                self._joints += np.clip(self._joint_target - self._joints, -max_step, max_step)
            if self._gripper_enabled and not self.estopped:
                max_step = GRIPPER_SPEED * dt
                self._gripper += float(np.clip(self._gripper_target - self._gripper, -max_step, max_step))

    def _publish(self) -> None:
        with self._lock:
            if self._feedback_paused:
                return
            reached = bool(np.all(np.abs(self._joint_target - self._joints) < REACHED_TOLERANCE))
            arm_status = ARM_STATUS_EMERGENCY_STOP if self.estopped else ARM_STATUS_NORMAL
            frames = [(STATUS_FEEDBACK, struct.pack(">BBBBBBH", self._ctrl_mode, arm_status, self._move_mode, 0,
                                                    0x00 if reached else 0x01, 0, self._error_code))]
            for pair, can_id in enumerate(JOINT_FEEDBACK):
                frames.append((can_id, struct.pack(">ii", _millideg(self._joints[2 * pair]),
                                                   _millideg(self._joints[2 * pair + 1]))))
            gripper_status = DRIVER_ENABLED_BIT if self._gripper_enabled else 0
            frames.append((GRIPPER_FEEDBACK, struct.pack(">ihBB", round(self._gripper * 1e6), 0, gripper_status, 0)))
            for joint, can_id in enumerate(LOW_SPEED_FEEDBACK):
                driver_status = DRIVER_ENABLED_BIT if self._joint_enabled[joint] else 0
                frames.append((can_id, struct.pack(">HhbBH", SUPPLY_DECIVOLT, DRIVER_CELSIUS, DRIVER_CELSIUS,
                                                   driver_status, 0)))
        for can_id, payload in frames:
            self._bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))


def demonstration(start, target, seconds: float = 6.0, hz: float = 50.0, gripper_open: float = 0.06,
                  gripper_closed: float = 0.01) -> np.ndarray:
    """A scripted demonstration as [T, 7] leader commands (6 joints rad, gripper m): reach the target with
    the gripper open, close it there, carry it back to the start and open it (smooth cosine profiles)."""
    start, target = np.asarray(start, dtype=np.float64), np.asarray(target, dtype=np.float64)
    n = max(4, int(seconds * hz))
    s = np.linspace(0.0, 1.0, n)
    out_and_back = 0.5 - 0.5 * np.cos(2 * np.pi * s)  # 0 -> 1 (at the target, s = 0.5) -> 0
    joints = start + out_and_back[:, None] * (target - start)
    grip = np.where((s > 0.45) & (s < 0.95), gripper_closed, gripper_open)
    return np.concatenate([joints, grip[:, None]], axis=1)


class FakeLeader(VirtualBusDevice):
    """A PiPer teaching (leader) arm on a virtual bus: it puts its joint and gripper commands on the bus
    (0x155-0x157, 0x159), as a leader arm in leader/follower mode does, following `trajectory` ([T, 7]:
    6 joints rad + gripper m, one row per 1/hz s), looping; `trajectory` may be an .npy/.npz file (a
    recorded teaching run, `trajectory` array in an .npz)."""

    thread_name = "fake-leader"

    def __init__(self, channel: str, trajectory, hz: float = 50.0):
        if isinstance(trajectory, (str, bytes)) or hasattr(trajectory, "__fspath__"):
            loaded = np.load(trajectory)
            trajectory = loaded["trajectory"] if hasattr(loaded, "files") else loaded
        self.trajectory = np.asarray(trajectory, dtype=np.float64)
        if self.trajectory.ndim != 2 or self.trajectory.shape[1] != N_JOINTS + 1 or not len(self.trajectory):
            raise ValueError(f"a leader trajectory is [T, {N_JOINTS + 1}] (joints rad + gripper m), "
                             f"got shape {self.trajectory.shape}")
        self.channel, self.period = channel, 1.0 / hz
        self.frames_sent = 0
        self._init_bus()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            row = self.trajectory[int((time.monotonic() - t0) / self.period) % len(self.trajectory)]
            md = [_millideg(j) for j in row[:N_JOINTS]]
            frames = [(JOINT_CTRL[p], struct.pack(">ii", md[2 * p], md[2 * p + 1])) for p in range(3)]
            frames.append((GRIPPER_CTRL, struct.pack(">iHBB", round(row[N_JOINTS] * 1e6), 1000, 0x01, 0)))
            for can_id, payload in frames:
                self._bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))
            self.frames_sent += 1
            self._stop.wait(self.period)
