"""A lerobot camera of synthetic or recorded frames: `type: cofact_fake`."""

from cofact_client.lerobot_notes import quiet_torchcodec
from lerobot_camera_cofact_fake.cofact_fake_camera import CofactFakeCamera
from lerobot_camera_cofact_fake.config_cofact_fake_camera import CofactFakeCameraConfig

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactFakeCamera", "CofactFakeCameraConfig"]
