"""The PiPer as a lerobot Robot. Observation and action: six joints (rad) and the gripper stroke (m), the units
`cofact-client piper` uses, plus the cameras. Every `send_action` goes through cofact_piper's safety layer
(joint limits, rate limits; stale feedback sends nothing), and returns the command actually sent, which is
what lerobot-record writes as the action. Connect enables and homes slowly; disconnect holds, never de-powers."""

from __future__ import annotations

import logging
import time
from functools import cached_property
from typing import Any

import numpy as np
from lerobot.cameras import make_cameras_from_configs
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceNotConnectedError

from cofact_client.runtime.robot import feedback_fresh
from cofact_piper import tool_errors
from cofact_piper.arm import N_JOINTS
from cofact_piper.bring_up import bring_up, hold_on_exit
from cofact_piper.cameras import CameraError
from cofact_piper.piper_robot import home
from cofact_piper.safety import SafetyFilter, SafetyLimits
from lerobot_robot_cofact_piper.config_cofact_piper import CofactPiperConfig

log = logging.getLogger(__name__)
JOINT_KEYS = tuple(f"joint_{i}.pos" for i in range(1, N_JOINTS + 1))
GRIPPER_KEY = "gripper.pos"
MOTOR_KEYS = (*JOINT_KEYS, GRIPPER_KEY)


def to_vector(action: dict[str, Any]) -> tuple[np.ndarray, float]:
    missing = [k for k in MOTOR_KEYS if k not in action]
    if missing:
        raise ValueError(f"a PiPer action needs {', '.join(MOTOR_KEYS)}; missing {', '.join(missing)}")
    return np.array([float(action[k]) for k in JOINT_KEYS]), float(action[GRIPPER_KEY])


def to_dict(joints: np.ndarray, gripper: float) -> dict[str, float]:
    return {**{k: float(v) for k, v in zip(JOINT_KEYS, joints, strict=True)}, GRIPPER_KEY: float(gripper)}


def safety_limits(config: CofactPiperConfig) -> SafetyLimits:
    limits = config.joint_limits
    missing = [k.removesuffix(".pos") for k in MOTOR_KEYS if k.removesuffix(".pos") not in limits]
    if missing:
        raise ValueError(f"--robot.joint_limits lacks {', '.join(missing)}")
    return SafetyLimits(joint_limits=np.array([limits[k.removesuffix(".pos")] for k in JOINT_KEYS], dtype=np.float64),
                        gripper_range=tuple(map(float, limits["gripper"])), max_joint_speed=config.max_joint_speed,
                        max_gripper_speed=config.max_gripper_speed)


class CofactPiper(Robot):
    config_class = CofactPiperConfig
    name = "cofact_piper"

    def __init__(self, config: CofactPiperConfig):
        super().__init__(config)
        tool_errors.install()  # in lerobot's tools, a missing arm or camera is one line and exit 2
        if not (config.virtual or config.fake_arm):
            tool_errors.uses_can("--robot.can_name", config.can_name, "--robot.fake_arm=true")
        self.config = config
        try:
            self.cameras = make_cameras_from_configs(config.cameras)
        except ValueError as exc:  # a RealSense named by a name that no connected camera has
            raise CameraError(f"cameras: {exc}") from exc
        self.safety = SafetyFilter(safety_limits(config))
        self.arm = None
        self._fake = None
        self._last_send: float | None = None
        self.limited_commands = 0
        self.held_for_stale_feedback = 0

    @cached_property
    def observation_features(self) -> dict[str, type | tuple]:
        cams = {k: (c.height, c.width, 3) for k, c in self.config.cameras.items()}
        return {**dict.fromkeys(MOTOR_KEYS, float), **cams}

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys(MOTOR_KEYS, float)

    @property
    def is_connected(self) -> bool:
        return self.arm is not None and all(c.is_connected for c in self.cameras.values())

    @property
    def is_calibrated(self) -> bool:
        return True  # the PiPer's encoders are absolute: nothing to calibrate

    def calibrate(self) -> None:
        """Nothing to calibrate (absolute encoders)."""

    def configure(self) -> None:
        """The arm is configured per command (MotionCtrl_2 before each joint target, in PiperArm)."""

    def connect(self, calibrate: bool = True) -> None:
        from cofact_piper.piper_arm import PiperArm

        cfg = self.config
        if cfg.fake_arm:
            from cofact_piper.fake_piper import FakePiper

            self._fake = FakePiper(cfg.can_name).start()
        arm = PiperArm(cfg.can_name, virtual=cfg.virtual or cfg.fake_arm)
        try:
            bring_up(arm, cfg.can_name, cfg.enable_timeout_s, cfg.feedback_deadline_s)
            for name, cam in self.cameras.items():
                try:
                    cam.connect()
                except (ConnectionError, ValueError, RuntimeError) as exc:  # lerobot's camera classes' refusals
                    raise CameraError(f"camera {name!r} ({cam}): {exc}") from exc
            if cfg.home:
                home(arm, self.safety, cfg.home_hz, cfg.feedback_deadline_s)
        except BaseException:
            self._release(arm)
            raise
        self.arm = arm
        self.safety.reanchor()
        log.info("%s connected on %s", self, cfg.can_name)

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        state = self.arm.state()
        obs: dict[str, Any] = to_dict(state.joints, state.gripper)
        for key, cam in self.cameras.items():
            obs[key] = cam.async_read()
        return obs

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        joints, gripper = to_vector(action)
        now = time.monotonic()
        state = self.arm.state()
        if not feedback_fresh(state, now, self.config.feedback_deadline_s):
            self.held_for_stale_feedback += 1  # nothing sent: the arm keeps its last target
            self.safety.reanchor()
            self._last_send = None
            return to_dict(state.joints, state.gripper)
        dt = 1.0 / self.config.home_hz if self._last_send is None else min(now - self._last_send, 0.5)
        self._last_send = now
        cmd = self.safety.joint_command(joints, gripper, state.joints, state.gripper, dt)
        self.limited_commands += cmd.limited
        self.arm.command(cmd.joints, cmd.gripper)
        return to_dict(cmd.joints, cmd.gripper)

    def disconnect(self) -> None:
        arm, self.arm = self.arm, None
        if arm is not None:
            self._release(arm)
        log.info("%s disconnected (holding; %d commands limited by the safety layer)", self, self.limited_commands)

    def _release(self, arm) -> None:
        hold_on_exit(arm)  # holding, never de-powering
        arm.close()
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        if self._fake is not None:
            self._fake.stop()
            self._fake = None
