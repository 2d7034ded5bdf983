"""The `cofact_pi05` lerobot policy type: lerobot's pi0.5 with CofactVLA defaults, optional model
dimensions, a local tokenizer, and CofactVLA's training options (CCR in the training forward,
language dropout).

lerobot finds it through its plugin mechanism (the `lerobot_policy_cofact` distribution imports
this module): by lerobot's naming convention the config, the policy class and the processor
factory `make_cofact_pi05_pre_post_processors` all live here, so `lerobot-train
--policy.type=cofact_pi05` trains it and `get_policy_class("cofact_pi05")` finds it.

lerobot builds pi0.5 only at its two hard-coded sizes (the `gemma_2b`/`gemma_300m` variants,
a 257152-token vocabulary and SigLIP-So400m). A checkpoint of another size (the tiny one the
tests use, or one trained here) records its dimensions in `config.json`; the policy is then
built by lerobot's own classes with those dimensions substituted while it is constructed.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05 import modeling_pi05, processor_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline, TokenizerProcessorStep
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from cofact_server.model.counterfactual import (
    CCRRequest,
    CCRSettings,
    backbone_depth,
    backbone_head_dim,
    default_ccr_layers,
    default_ccr_top_k,
    prefix_with_counterfactual,
    select_rows,
)
from cofact_server.model.prompt_mask import task_token_mask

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
    # Backbone layers whose K/V CCR cleans; None = the paper's 15 and 16 of 18 at the same relative depth
    # (counterfactual.default_ccr_layers: only the last layer of a 4-layer backbone).
    ccr_layers: list[int] | None = None
    # Most bias directions CCR removes per K/V head; None = the paper's 16 of 256 as a share of head_dim.
    ccr_top_k: int | None = None
    # A direction is a bias direction when its eigenvalue exceeds ccr_eps * max|lambda| ("relative", the default:
    # scale-free, so one value holds for every layer, K and V alike) or ccr_eps itself ("absolute", the paper's
    # lambda > epsilon, whose value the paper does not give and whose units are those of the K/V variance).
    ccr_eps: float = 1e-3
    ccr_eps_mode: str = "relative"
    # "forward" (the paper's text): cleaned inside the backbone pass, before each chosen layer's attention;
    # "cache": cleaned on the KV cache after the pass (counterfactual.CCR_PLACEMENTS).
    ccr_placement: str = "forward"
    ccr_solver: str = "eigh"
    # Observation keys of the openpi wire format -> this checkpoint's input features.
    wire_keys: dict[str, str] = field(default_factory=dict)
    # A local tokenizer directory (None: the offline word-level one for small dimensions, else PaliGemma's).
    tokenizer_path: str | None = None
    # Training: CCR at ccr_layers with strength cofact_beta in the training forward, so the action expert
    # learns on the cleaned K/V it sees at inference.
    train_ccr: bool = True
    # Training: P(a sample's task tokens are masked out of attention), so the counterfactual (task-masked)
    # branch is trained in distribution rather than extrapolated.
    language_dropout: float = 0.1

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.language_dropout <= 1.0:
            raise ValueError(f"language_dropout must be in [0, 1], got {self.language_dropout}")
        if self.cofact_beta < 0:
            raise ValueError(f"cofact_beta must be >= 0, got {self.cofact_beta}")
        # names a bad CCR field when the config is made (the layers are checked against the depth later)
        CCRSettings((), 1 if self.ccr_top_k is None else self.ccr_top_k, self.ccr_eps, self.ccr_eps_mode,
                    self.ccr_placement, self.ccr_solver)

    def dimensions(self) -> ModelDimensions | None:
        return None if self.model_dimensions is None else ModelDimensions(**self.model_dimensions)

    def ccr_settings(self, depth: int, head_dim: int) -> CCRSettings:
        layers = tuple(self.ccr_layers) if self.ccr_layers else default_ccr_layers(depth)
        top_k = self.ccr_top_k if self.ccr_top_k is not None else default_ccr_top_k(head_dim)
        return CCRSettings(layers, top_k, self.ccr_eps, self.ccr_eps_mode, self.ccr_placement,
                           self.ccr_solver).check_depth(depth)


class CofactPI05Policy(PI05Policy):
    """lerobot's PI05Policy built at the configured dimensions (inference runs through CofactPI05)."""

    config_class = CofactPI05Config
    name = "cofact_pi05"

    def __init__(self, config: CofactPI05Config, **kwargs):
        with pi05_dimensions(config.dimensions()):
            super().__init__(config, **kwargs)
        self._tokenizer = None

    @property
    def tokenizer(self):
        """The prompt tokenizer, for the task span the counterfactual branch masks out."""
        if self._tokenizer is None:
            self._tokenizer = load_tokenizer(self.config)
        return self._tokenizer

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[torch.Tensor, dict]:
        """lerobot's pi0.5 flow-matching loss, with language dropout and CCR when training."""
        c = self.config
        ccr_on = c.train_ccr and c.cofact_beta > 0
        if not self.training or (not ccr_on and c.language_dropout == 0):
            return super().forward(batch, reduction)
        images, img_masks = self._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        task_masks = task_token_mask(self.tokenizer, list(batch["task"]), tokens.shape[1],
                                     expected_ids=tokens).to(tokens.device)
        b = tokens.shape[0]
        dropped = torch.rand(b, device=tokens.device) < c.language_dropout
        masks = masks & ~(task_masks & dropped[:, None])  # exactly the counterfactual branch's input
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(b, actions.device)
        if not ccr_on:
            losses = self.model.forward(images, img_masks, tokens, masks, actions, noise, time)
        else:
            losses = self._ccr_loss(images, img_masks, tokens, masks, task_masks, actions, noise, time)
        losses = losses[:, :, : c.output_features[ACTION].shape[0]]
        loss_dict = {"loss_per_dim": losses.mean(dim=[0, 1]).detach().cpu().numpy().tolist(),
                     "language_dropped": float(dropped.float().mean())}
        if reduction == "none":
            per_sample = losses.mean(dim=(1, 2))
            loss_dict["loss"] = per_sample.mean().item()
            return per_sample, loss_dict
        loss = losses.mean()
        loss_dict["loss"] = loss.item()
        return loss, loss_dict

    def _ccr_loss(self, images, img_masks, tokens, masks, task_masks, actions, noise, time) -> torch.Tensor:
        """The prefix pass over factual + counterfactual rows with CCR on the factual K/V at cofact_beta (at
        ccr_placement), then the action expert on the cleaned cache: the same computation as inference, with
        gradients."""
        b, dev = tokens.shape[0], tokens.device
        rows = list(range(b))
        request = CCRRequest(torch.arange(b, device=dev), torch.arange(b, 2 * b, device=dev),
                             torch.full((b,), float(self.config.cofact_beta), device=dev),
                             self.config.ccr_settings(backbone_depth(self.model), backbone_head_dim(self.model)))
        pad_masks, cache = prefix_with_counterfactual(self.model, images, img_masks, tokens, masks, task_masks, rows,
                                                      ccr_request=request)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        v_t = self.model.denoise_step(prefix_pad_masks=pad_masks[:b], past_key_values=select_rows(cache, rows),
                                      x_t=x_t, timestep=time)
        return F.mse_loss(noise - actions, v_t, reduction="none")


def load_tokenizer(config: PI05Config):
    """The checkpoint's tokenizer: config.tokenizer_path, else the offline word-level one for small models."""
    path = getattr(config, "tokenizer_path", None)
    if path:
        from transformers import AutoTokenizer

        return AutoTokenizer.from_pretrained(path, local_files_only=True)
    dims = config.dimensions() if isinstance(config, CofactPI05Config) else None
    if dims is None:
        raise ValueError("a full-size pi0.5 needs policy.tokenizer_path (PaliGemma's tokenizer is on the hub only)")
    from cofact_server.model.tokenizer import build_tokenizer

    return build_tokenizer(dims.vocab_size)


@contextmanager
def _pi05_tokenizer(tokenizer) -> Iterator[None]:
    """make_pi05_pre_post_processors names the hub-only PaliGemma tokenizer; hand it ours instead."""
    saved = processor_pi05.TokenizerProcessorStep
    processor_pi05.TokenizerProcessorStep = functools.partial(TokenizerProcessorStep, tokenizer=tokenizer)
    try:
        yield
    finally:
        processor_pi05.TokenizerProcessorStep = saved


def make_processors(config: PI05Config, dataset_stats: dict | None,
                    tokenizer) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """lerobot's own pi0.5 pre/post-processing pipelines, with a local tokenizer."""
    with _pi05_tokenizer(tokenizer):
        return processor_pi05.make_pi05_pre_post_processors(config, dataset_stats=dataset_stats)


def make_cofact_pi05_pre_post_processors(config: CofactPI05Config, dataset_stats: dict | None = None):
    """lerobot's processor factory for the cofact_pi05 type (found by name by lerobot-train)."""
    return make_processors(config, dataset_stats, load_tokenizer(config))
