"""The PiPer's teaching arm as a lerobot Teleoperator: its joint commands, read over CAN, in the follower's
action keys and units (joint_N.pos in rad, gripper.pos in m)."""

from __future__ import annotations

from functools import cached_property
from typing import Any

from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceNotConnectedError

from cofact_piper import tool_errors
from cofact_piper.tasks import HOME_POSE
from lerobot_teleoperator_cofact_piper.config_cofact_piper_leader import CofactPiperLeaderConfig

JOINT_KEYS = tuple(f"joint_{i}.pos" for i in range(1, 7))
GRIPPER_KEY = "gripper.pos"
# Where the scripted demonstration reaches: in front of and below the home pose (rad), inside the limits.
DEMO_TARGET = (0.35, 0.95, -0.95, 0.1, 0.5, 0.2)


class CofactPiperLeader(Teleoperator):
    config_class = CofactPiperLeaderConfig
    name = "cofact_piper_leader"

    def __init__(self, config: CofactPiperLeaderConfig):
        super().__init__(config)
        tool_errors.install()  # in lerobot's tools, no leader arm on the bus is one line and exit 2
        if not (config.virtual or config.fake):
            tool_errors.uses_can("--teleop.can_name", config.can_name, "--teleop.fake=demo")
        self.config = config
        self._leader = None
        self._fake = None

    @cached_property
    def action_features(self) -> dict[str, type]:
        return dict.fromkeys((*JOINT_KEYS, GRIPPER_KEY), float)

    @cached_property
    def feedback_features(self) -> dict[str, type]:
        return {}

    @property
    def is_connected(self) -> bool:
        return self._leader is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate (absolute encoders)."""

    def configure(self) -> None:
        """The teaching arm is put in leader mode on the arm itself (AgileX's teaching button)."""

    def connect(self, calibrate: bool = True) -> None:
        from cofact_piper.leader import PiperLeader

        cfg = self.config
        if cfg.fake:
            from cofact_piper.fake_piper import FakeLeader, demonstration

            script = (demonstration(HOME_POSE[0], DEMO_TARGET, cfg.fake_seconds, cfg.fake_hz, HOME_POSE[1])
                      if cfg.fake == "demo" else cfg.fake)
            self._fake = FakeLeader(cfg.can_name, script, cfg.fake_hz).start()
        leader = PiperLeader(cfg.can_name, virtual=cfg.virtual or bool(cfg.fake))
        try:
            leader.connect(cfg.connect_timeout_s)
        except BaseException:
            self._stop_fake()
            raise
        self._leader = leader

    def get_action(self) -> dict[str, Any]:
        if self._leader is None:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        joints, gripper = self._leader.read()
        return {**{k: float(v) for k, v in zip(JOINT_KEYS, joints, strict=True)}, GRIPPER_KEY: gripper}

    def send_feedback(self, feedback: dict[str, Any]) -> None:
        """The teaching arm takes no feedback."""

    def disconnect(self) -> None:
        if self._leader is not None:
            self._leader.close()
            self._leader = None
        self._stop_fake()

    def _stop_fake(self) -> None:
        if self._fake is not None:
            self._fake.stop()
            self._fake = None
