from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

from cofact_piper.arm import GRIPPER_RANGE, JOINT_LIMITS


def piper_joint_limits() -> dict[str, tuple[float, float]]:
    """AgileX's joint limits (rad) and the gripper's stroke (m), keyed by motor as lerobot's own arms key theirs."""
    return {**{f"joint_{i}": (float(lo), float(hi)) for i, (lo, hi) in enumerate(JOINT_LIMITS, 1)},
            "gripper": (float(GRIPPER_RANGE[0]), float(GRIPPER_RANGE[1]))}


@RobotConfig.register_subclass("cofact_piper")
@dataclass
class CofactPiperConfig(RobotConfig):
    """A PiPer on one CAN port. Cameras: lerobot's own configs, e.g. two `intelrealsense` with their serials
    (keys `top` and `wrist`, the names `cofact-client piper` uses)."""

    can_name: str = "can0"
    virtual: bool = False  # python-can's virtual bus instead of SocketCAN (something else must play the arm)
    fake_arm: bool = False  # play a simulated PiPer on a virtual bus in this process (implies virtual)
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    # every action is clamped into these (less the safety layer's margin); narrower ones may be passed
    joint_limits: dict[str, tuple[float, float]] = field(default_factory=piper_joint_limits)
    max_joint_speed: float = 0.5  # rad/s, the safety layer's rate limit
    max_gripper_speed: float = 0.05  # m/s
    feedback_deadline_s: float = 0.25  # older joint feedback: nothing is sent, the arm holds
    enable_timeout_s: float = 5.0
    home: bool = True  # on connect, move slowly to the tasks' home pose
    home_hz: float = 10.0
