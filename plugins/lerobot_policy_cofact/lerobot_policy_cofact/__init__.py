"""lerobot plugin entry point for the `cofact_pi05` policy type.

Importing it registers CofactPI05Config with lerobot; the config, policy and processor factory
live in cofact_server.model.lerobot_policy, where lerobot's naming convention looks them up.
"""

from cofact_server.model.lerobot_policy import (  # noqa: F401
    CofactPI05Config,
    CofactPI05Policy,
    make_cofact_pi05_pre_post_processors,
)

__all__ = ["CofactPI05Config", "CofactPI05Policy", "make_cofact_pi05_pre_post_processors"]
