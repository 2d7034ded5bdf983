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
from typing import Any, Literal

import torch
import torch.nn.functional as F
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05 import modeling_pi05, processor_pi05
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry, TokenizerProcessorStep
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from cofact_client.vocabulary import DEFAULT_BETA, DEFAULT_GAMMA
from cofact_server.model.engine.counterfactual import (
    CCRRequest,
    CCRSettings,
    backbone_depth,
    backbone_head_dim,
    default_ccr_layers,
    default_ccr_top_k,
    prefix_with_counterfactual,
    select_rows,
)
from cofact_server.model.engine.prefix_layout import compact_prefix_inputs
from cofact_server.model.method import guidance
from cofact_server.model.method.prompt_mask import task_token_mask

GEMMA_FIELDS = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
VISION_FIELDS = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size")

_construction_lock = threading.Lock()
# The action-level modes by name: a Literal, so lerobot's command line refuses an unknown --policy.cofact_mode as
# argparse does (its usage, one error line naming the choices, exit 2).
CofactMode = Literal[tuple(guidance.GUIDANCE_MODES)]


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
    cofact_mode: CofactMode = "opg"
    cofact_gamma: float = DEFAULT_GAMMA
    cofact_beta: float = DEFAULT_BETA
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
        from cofact_server.model.params import CofactParams  # names a bad mode, gamma or beta when the config is made

        try:
            CofactParams(self.cofact_mode, self.cofact_gamma, self.cofact_beta)
        except ValueError as exc:
            raise ValueError(str(exc).replace("cofact.", "cofact_")) from None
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
    compact_prefix = True  # the training forward's prefix without empty cameras and prompt padding (prefix_layout.py)

    def __init__(self, config: CofactPI05Config, **kwargs):
        with pi05_dimensions(config.dimensions()):
            super().__init__(config, **kwargs)
        self._tokenizer = None

    def predict_action_chunk(self, batch: dict[str, Any], noise: torch.Tensor | None = None,
                             **kwargs) -> torch.Tensor:
        """Action chunks for a preprocessed batch (lerobot's own loops: lerobot-eval, lerobot-record, the async
        server), run by CofactVLA's counterfactual engine with the config's cofact_mode, cofact_gamma and
        cofact_beta. Mode none with beta 0 is lerobot's pi0.5, the same noise drawn the same way."""
        if kwargs:  # lerobot's real-time chunking arguments: its own path
            return super().predict_action_chunk(batch, noise=noise, **kwargs)
        from cofact_server.model.engine.cofact_pi05 import PreparedBatch
        from cofact_server.model.params import CofactParams

        self.eval()
        c = self.config
        images, img_masks = self._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        b = tokens.shape[0]
        if noise is None:  # drawn as lerobot's sample_actions draws it
            noise = self.model.sample_noise((b, c.chunk_size, c.max_action_dim), tokens.device)
        task_masks = task_token_mask(self.tokenizer, list(batch["task"]), tokens.shape[1],
                                     expected_ids=tokens).to(tokens.device)
        params = [CofactParams(c.cofact_mode, c.cofact_gamma, c.cofact_beta)] * b
        prepared = PreparedBatch(images, img_masks, tokens, masks.bool(), task_masks)
        with torch.no_grad():
            actions = self.engine.sample_actions(prepared, params, noise=noise)
        return actions[:, :, : c.output_features[ACTION].shape[0]]

    @property
    def engine(self):
        """CofactVLA's batched engine over this policy's model (made on first use)."""
        if getattr(self, "_engine", None) is None:
            from pathlib import Path

            from cofact_server.model.checkpoints.loaded import LoadedPolicy
            from cofact_server.model.engine.cofact_pi05 import CofactPI05

            pre, post = make_processors(self.config, None, self.tokenizer)
            self._engine = CofactPI05(LoadedPolicy(self, pre, post, Path(self.config.pretrained_path or ".")))
        return self._engine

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
        if self.compact_prefix:  # the same loss, without the masked tokens
            images, img_masks, tokens, masks, (task_masks,) = compact_prefix_inputs(images, img_masks, tokens, masks,
                                                                                   task_masks)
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
    if dims is None:  # the one lerobot's pi0.5 processors name (gated on the hub: a cached copy or a login)
        from transformers import AutoTokenizer

        from cofact_server.model.checkpoints.prompt_tokenizer import PALIGEMMA_TOKENIZER

        return AutoTokenizer.from_pretrained(PALIGEMMA_TOKENIZER)
    from cofact_server.model.checkpoints.word_tokenizer import build_tokenizer

    return build_tokenizer(dims.vocab_size)


WORD_TOKENIZER_STEP = "cofact_word_tokenizer_processor"


@ProcessorStepRegistry.register(name=WORD_TOKENIZER_STEP)
@dataclass
class WordTokenizerProcessorStep(TokenizerProcessorStep):
    """lerobot's tokenizer step for a small model's offline word-level tokenizer (tokenizer.build_tokenizer),
    which it rebuilds from its vocabulary size: the saved step names no file or directory, so lerobot's own
    make_pre_post_processors(config, pretrained_path=...) loads it on any machine, offline."""

    vocab_size: int | None = None

    def __post_init__(self):
        if self.tokenizer is None and self.tokenizer_name is None and self.vocab_size is not None:
            from cofact_server.model.checkpoints.word_tokenizer import build_tokenizer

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
    """The vocabulary size when `tokenizer` is exactly tokenizer.build_tokenizer(size) for the config's size."""
    from cofact_server.model.checkpoints.word_tokenizer import build_tokenizer

    dims = config.dimensions() if isinstance(config, CofactPI05Config) else None
    if dims is None or tokenizer is None or getattr(config, "tokenizer_path", None):
        return None
    same = tokenizer.get_vocab() == build_tokenizer(dims.vocab_size).get_vocab()
    return dims.vocab_size if same else None


def make_cofact_pi05_pre_post_processors(config: CofactPI05Config, dataset_stats: dict | None = None):
    """lerobot's processor factory for the cofact_pi05 type (found by name by lerobot-train)."""
    return make_processors(config, dataset_stats, load_tokenizer(config))
