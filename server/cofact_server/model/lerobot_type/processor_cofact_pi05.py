"""The `cofact_pi05` policy type's processors: lerobot's own pi0.5 pre/post-processing pipelines with a local
tokenizer (`make_processors`), the word-level tokenizer step a small checkpoint saves (`WordTokenizerProcessorStep`,
registered as `cofact_word_tokenizer_processor`), and `make_cofact_pi05_pre_post_processors`, which lerobot's
`make_pre_post_processors` finds here by its naming convention (configuration_* -> processor_*).
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from lerobot.policies.pi05 import processor_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry, TokenizerProcessorStep

from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

# The prompt tokenizer make_pi05_pre_post_processors names.
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


def load_tokenizer(config: PI05Config):
    """The checkpoint's tokenizer: config.tokenizer_path, else the offline word-level one for small models."""
    path = getattr(config, "tokenizer_path", None)
    if path:
        from transformers import AutoTokenizer

        return AutoTokenizer.from_pretrained(path, local_files_only=True)
    dims = config.dimensions() if isinstance(config, CofactPI05Config) else None
    if dims is None:  # the one lerobot's pi0.5 processors name (gated on the hub: a cached copy or a login)
        from transformers import AutoTokenizer

        return AutoTokenizer.from_pretrained(PALIGEMMA_TOKENIZER)
    return build_tokenizer(dims.vocab_size)


WORD_TOKENIZER_STEP = "cofact_word_tokenizer_processor"


@ProcessorStepRegistry.register(name=WORD_TOKENIZER_STEP)
@dataclass
class WordTokenizerProcessorStep(TokenizerProcessorStep):
    """lerobot's tokenizer step for a small model's offline word-level tokenizer (word_tokenizer.build_tokenizer),
    which it rebuilds from its vocabulary size: the saved step names no file or directory, so lerobot's own
    make_pre_post_processors(config, pretrained_path=...) loads it on any machine, offline."""

    vocab_size: int | None = None

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name is None and self.vocab_size is not None:
            self.tokenizer = build_tokenizer(self.vocab_size)
        super().__post_init__()

    def get_config(self) -> dict[str, Any]:
        config = super().get_config()
        if self.vocab_size is not None:
            config["vocab_size"] = self.vocab_size
        return config


@contextmanager
def _pi05_tokenizer(tokenizer, vocab_size: int | None = None) -> Iterator[None]:
    """make_pi05_pre_post_processors names the hub-only PaliGemma tokenizer; hand it ours instead (the word-level
    step when the tokenizer is the offline word-level one of `vocab_size` words)."""
    saved = processor_pi05.TokenizerProcessorStep
    if vocab_size is not None:
        def word_step(**kwargs):  # lerobot's factory names PaliGemma's tokenizer: the word-level step names none
            return WordTokenizerProcessorStep(**{**kwargs, "tokenizer_name": None, "vocab_size": vocab_size})
        processor_pi05.TokenizerProcessorStep = word_step
    else:
        processor_pi05.TokenizerProcessorStep = functools.partial(TokenizerProcessorStep, tokenizer=tokenizer)
    try:
        yield
    finally:
        processor_pi05.TokenizerProcessorStep = saved


def make_processors(config: PI05Config, dataset_stats: dict | None,
                    tokenizer) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """lerobot's own pi0.5 pre/post-processing pipelines, with a local tokenizer (saved as the word-level step when
    it is the offline word-level tokenizer of the config's vocabulary, so the saved JSON names no path)."""
    with _pi05_tokenizer(tokenizer, word_vocab_size(config, tokenizer)):
        return processor_pi05.make_pi05_pre_post_processors(config, dataset_stats=dataset_stats)


def word_vocab_size(config: PI05Config, tokenizer) -> int | None:
    """The vocabulary size when `tokenizer` is exactly word_tokenizer.build_tokenizer(size) for the config's size."""
    dims = config.dimensions() if isinstance(config, CofactPI05Config) else None
    if dims is None or tokenizer is None or getattr(config, "tokenizer_path", None):
        return None
    same = tokenizer.get_vocab() == build_tokenizer(dims.vocab_size).get_vocab()
    return dims.vocab_size if same else None


def make_cofact_pi05_pre_post_processors(config: CofactPI05Config, dataset_stats: dict | None = None):
    """lerobot's processor factory for the cofact_pi05 type (found by name by lerobot-train)."""
    return make_processors(config, dataset_stats, load_tokenizer(config))
