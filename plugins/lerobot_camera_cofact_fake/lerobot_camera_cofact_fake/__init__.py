"""A lerobot camera of synthetic or recorded frames: `type: cofact_fake`."""

from lerobot_camera_cofact_fake.cofact_fake_camera import CofactFakeCamera
from lerobot_camera_cofact_fake.config_cofact_fake_camera import CofactFakeCameraConfig

__all__ = ["CofactFakeCamera", "CofactFakeCameraConfig"]
