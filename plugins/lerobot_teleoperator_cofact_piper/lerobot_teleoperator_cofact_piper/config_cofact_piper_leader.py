from __future__ import annotations

from dataclasses import dataclass

from lerobot.teleoperators.config import TeleoperatorConfig


@TeleoperatorConfig.register_subclass("cofact_piper_leader")
@dataclass
class CofactPiperLeaderConfig(TeleoperatorConfig):
    """The teaching arm on its own CAN port (the follower is on another)."""

    can_name: str = "can1"
    virtual: bool = False  # python-can's virtual bus instead of SocketCAN
    connect_timeout_s: float = 2.0  # no joint commands on the bus within this: "no leader arm"
    # Play a simulated leader arm on a virtual bus in this process (implies virtual): "demo" (reach a target
    # and come back, a few seconds per demonstration) or a recorded trajectory (.npy [T, 7], or .npz with
    # a `trajectory` array: joints rad + gripper m at fake_hz).
    fake: str | None = None
    fake_seconds: float = 6.0
    fake_hz: float = 50.0
