"""The `cofact_pi05` lerobot policy type: lerobot's pi0.5 with CofactVLA defaults and
optional model dimensions.

lerobot builds pi0.5 only at its two hard-coded sizes (the `gemma_2b`/`gemma_300m` variants,
a 257152-token vocabulary and SigLIP-So400m). A checkpoint of another size (the tiny one the
tests use, or one trained here) records its dimensions in `config.json`; the policy is then
built by lerobot's own classes with those dimensions substituted while it is constructed.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterator

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy

GEMMA_FIELDS = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
VISION_FIELDS = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size")

_construction_lock = threading.Lock()


@dataclass
class ModelDimensions:
    """Sizes that lerobot's pi0.5 hard-codes. `vlm`/`expert` take GEMMA_FIELDS, `vision` VISION_FIELDS."""

    vlm: dict[str, int]
    expert: dict[str, int]
    vision: dict[str, int]
    vocab_size: int

    def __post_init__(self) -> None:
        for name, part, fields in (("vlm", self.vlm, GEMMA_FIELDS), ("expert", self.expert, GEMMA_FIELDS),
                                   ("vision", self.vision, VISION_FIELDS)):
            if set(part) != set(fields):
                raise ValueError(f"model_dimensions.{name} needs exactly {fields}, got {sorted(part)}")
        if self.vlm["depth"] != self.expert["depth"]:
            raise ValueError("model_dimensions: the backbone and the action expert must have the same depth")
        for key in ("num_kv_heads", "head_dim"):
            if self.vlm[key] != self.expert[key]:
                raise ValueError(f"model_dimensions: the expert attends to the backbone's cache, so {key} must match")
        # lerobot 0.6.1 reshapes attention outputs as 1 * 8 * head_dim in its joint forward.
        if self.vlm["num_heads"] != 8 or self.expert["num_heads"] != 8:
            raise ValueError("model_dimensions: lerobot's pi0.5 assumes num_heads = 8")


@contextmanager
def pi05_dimensions(dims: ModelDimensions | None) -> Iterator[None]:
    """While active, lerobot's pi0.5 classes build a model of the given dimensions."""
    if dims is None:
        yield
        return
    with _construction_lock:
        saved = (modeling_pi05.get_gemma_config, modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma,
                 modeling_pi05.PiGemmaForCausalLM)
        get_config, vlm_cls, expert_cls = saved
        sizes = {"gemma_2b": dims.vlm, "gemma_300m": dims.expert}

        def gemma_config(variant: str):
            return modeling_pi05.GemmaConfig(**sizes[variant])

        def build_vlm(config):
            config._vocab_size = dims.vocab_size  # noqa: SLF001
            config.image_token_index = dims.vocab_size
            config.text_config.vocab_size = dims.vocab_size
            for key, value in dims.vision.items():
                setattr(config.vision_config, key, value)
            config.vision_config.projection_dim = dims.vlm["width"]
            config.projection_dim = dims.vlm["width"]
            config.text_config.hidden_size = dims.vlm["width"]
            config.hidden_size = dims.vlm["width"]
            return vlm_cls(config=config)

        def build_expert(config):
            config.vocab_size = dims.vocab_size
            return expert_cls(config=config)

        modeling_pi05.get_gemma_config = gemma_config
        modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma = build_vlm
        modeling_pi05.PiGemmaForCausalLM = build_expert
        try:
            yield
        finally:
            (modeling_pi05.get_gemma_config, modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma,
             modeling_pi05.PiGemmaForCausalLM) = saved


@PreTrainedConfig.register_subclass("cofact_pi05")
@dataclass
class CofactPI05Config(PI05Config):
    """pi0.5 plus the CofactVLA defaults (paper, table 5) and optional model dimensions."""

    model_dimensions: dict[str, Any] | None = None
    cofact_mode: str = "opg"
    cofact_gamma: float = 2.0
    cofact_beta: float = 0.15
    # Backbone layers whose K/V CCR cleans; None = [15, 16] for 18 layers, else the last two.
    ccr_layers: list[int] | None = None
    ccr_top_k: int = 16
    ccr_eps: float = 1e-3
    ccr_solver: str = "eigh"
    # Observation keys of the openpi wire format -> this checkpoint's input features.
    wire_keys: dict[str, str] = field(default_factory=dict)

    def dimensions(self) -> ModelDimensions | None:
        return None if self.model_dimensions is None else ModelDimensions(**self.model_dimensions)


class CofactPI05Policy(PI05Policy):
    """lerobot's PI05Policy built at the configured dimensions (inference runs through CofactPI05)."""

    config_class = CofactPI05Config
    name = "cofact_pi05"

    def __init__(self, config: CofactPI05Config, **kwargs):
        with pi05_dimensions(config.dimensions()):
            super().__init__(config, **kwargs)
