"""What the engine runs: a policy, its processors, where it came from and the CCR settings its checkpoint declares.

The loader (checkpoints/loading.py) and the lerobot policy type both build one; the engine imports neither of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline, TokenizerProcessorStep

from cofact_server.model.method.ccr import CCRSettings


@dataclass
class LoadedPolicy:
    policy: PI05Policy
    preprocessor: PolicyProcessorPipeline
    postprocessor: PolicyProcessorPipeline
    path: Path
    tokenizer_source: str = ""  # where the prompt tokenizer came from, in words
    # the CCR settings the checkpoint's config declares; None: the paper's footprint scaled to the model
    ccr_settings: CCRSettings | None = None

    @property
    def tokenizer(self):
        for step in self.preprocessor.steps:
            if isinstance(step, TokenizerProcessorStep):
                return step.input_tokenizer
        raise ValueError(f"{self.path}: the preprocessor has no tokenizer step")
