"""lerobot plugin entry point for the `cofact_libero` env type: importing it registers CofactLiberoEnv with lerobot."""

from cofact_client.lerobot_notes import quiet_torchcodec
from lerobot_env_cofact_libero.config import CofactLiberoEnv

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactLiberoEnv"]
