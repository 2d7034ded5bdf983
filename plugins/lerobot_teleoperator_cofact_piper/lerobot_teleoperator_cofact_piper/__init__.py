"""The PiPer's teaching (leader) arm as a lerobot Teleoperator: `--teleop.type=cofact_piper_leader`."""

from lerobot_teleoperator_cofact_piper.cofact_piper_leader import CofactPiperLeader
from lerobot_teleoperator_cofact_piper.config_cofact_piper_leader import CofactPiperLeaderConfig

__all__ = ["CofactPiperLeader", "CofactPiperLeaderConfig"]
