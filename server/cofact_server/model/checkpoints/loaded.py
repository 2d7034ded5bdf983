"""What loading a checkpoint gives (`LoadedPolicy`: the policy, its processors, where it came from) and the error a
checkpoint that cannot be loaded as it is raises (`CheckpointError`). Beneath loading.py, which builds the policy
type: the policy type and the engine take a LoadedPolicy without importing the loader.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline, TokenizerProcessorStep


class CheckpointError(RuntimeError):
    """A checkpoint directory cannot be loaded as it is; the message says what is wrong."""


@dataclass
class LoadedPolicy:
    policy: PI05Policy
    preprocessor: PolicyProcessorPipeline
    postprocessor: PolicyProcessorPipeline
    path: Path
    tokenizer_source: str = ""  # where the prompt tokenizer came from, in words

    @property
    def tokenizer(self):
        for step in self.preprocessor.steps:
            if isinstance(step, TokenizerProcessorStep):
                return step.input_tokenizer
        raise CheckpointError(f"{self.path}: the preprocessor has no tokenizer step")
