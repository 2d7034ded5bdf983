"""lerobot plugin entry point for the `cofact_reach` env type: importing it registers CofactReachEnv with lerobot."""

from cofact_client.lerobot_notes import quiet_torchcodec
from lerobot_env_cofact_reach.reach_gym import CofactReachEnv, ReachGymEnv

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactReachEnv", "ReachGymEnv"]
