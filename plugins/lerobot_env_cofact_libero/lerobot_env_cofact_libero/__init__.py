"""lerobot plugin entry point for the `cofact_libero` env type: importing it registers CofactLiberoEnv with lerobot."""

from lerobot_env_cofact_libero.config import CofactLiberoEnv

__all__ = ["CofactLiberoEnv"]
