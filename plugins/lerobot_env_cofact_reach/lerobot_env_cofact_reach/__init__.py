"""lerobot plugin entry point for the `cofact_reach` env type: importing it registers CofactReachEnv with lerobot."""

from lerobot_env_cofact_reach.reach_gym import CofactReachEnv, ReachGymEnv

__all__ = ["CofactReachEnv", "ReachGymEnv"]
