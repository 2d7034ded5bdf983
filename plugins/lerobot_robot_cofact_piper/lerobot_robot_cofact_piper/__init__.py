"""The AgileX PiPer as a lerobot Robot: `--robot.type=cofact_piper`."""

from cofact_client.lerobot_notes import quiet_torchcodec
from lerobot_robot_cofact_piper.cofact_piper_robot import CofactPiper
from lerobot_robot_cofact_piper.config_cofact_piper import CofactPiperConfig

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactPiper", "CofactPiperConfig"]
