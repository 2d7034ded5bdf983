"""The AgileX PiPer as a lerobot Robot: `--robot.type=cofact_piper`."""

from lerobot_robot_cofact_piper.cofact_piper_robot import CofactPiper
from lerobot_robot_cofact_piper.config_cofact_piper import CofactPiperConfig

__all__ = ["CofactPiper", "CofactPiperConfig"]
