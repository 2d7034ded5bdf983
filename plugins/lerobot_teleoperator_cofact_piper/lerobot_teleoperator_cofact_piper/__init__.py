"""The PiPer's teaching (leader) arm as a lerobot Teleoperator: `--teleop.type=cofact_piper_leader`."""

from cofact_client.lerobot_notes import quiet_torchcodec
from lerobot_teleoperator_cofact_piper.cofact_piper_leader import CofactPiperLeader
from lerobot_teleoperator_cofact_piper.config_cofact_piper_leader import CofactPiperLeaderConfig

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactPiperLeader", "CofactPiperLeaderConfig"]
