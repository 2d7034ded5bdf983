"""lerobot plugin entry point for the `cofact_pi05` policy type.

Importing it registers CofactPI05Config with lerobot and the type's tokenizer step with lerobot's processor
registry; the type is laid out as lerobot lays out its own policies, in cofact_server.model.lerobot_type:
configuration_cofact_pi05 (the config), modeling_cofact_pi05 (the policy) and processor_cofact_pi05 (the
processor factory), where lerobot's naming convention looks them up.
"""

from cofact_client.lerobot_notes import quiet_torchcodec
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.lerobot_type.processor_cofact_pi05 import make_cofact_pi05_pre_post_processors

quiet_torchcodec()  # one line for lerobot's torchcodec note: plugins load before its command line

__all__ = ["CofactPI05Config", "CofactPI05Policy", "make_cofact_pi05_pre_post_processors"]
