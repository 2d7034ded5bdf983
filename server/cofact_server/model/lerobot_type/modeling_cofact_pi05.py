"""The `cofact_pi05` policy: lerobot's PI05Policy built at the configured model dimensions, whose inference in
lerobot's own loops runs CofactVLA's counterfactual engine and whose training forward adds CCR and language dropout.

lerobot's `get_policy_class("cofact_pi05")` finds `CofactPI05Policy` here by its naming convention
(configuration_* -> modeling_*), so `lerobot-train --policy.type=cofact_pi05` trains it.

lerobot builds pi0.5 only at its two hard-coded sizes (the `gemma_2b`/`gemma_300m` variants,
a 257152-token vocabulary and SigLIP-So400m). A checkpoint of another size (the tiny one the
tests use, or one trained here) records its dimensions in `config.json`; the policy is then
built by lerobot's own classes with those dimensions substituted while it is constructed.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.pi05 import modeling_pi05
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from cofact_server.model.engine.cofact_pi05 import CofactPI05, PreparedBatch
from cofact_server.model.engine.counterfactual import (
    CCRRequest,
    backbone_depth,
    backbone_head_dim,
    prefix_with_counterfactual,
    select_rows,
)
from cofact_server.model.engine.loaded_policy import LoadedPolicy
from cofact_server.model.engine.prefix_layout import compact_prefix_inputs
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config, ModelDimensions
from cofact_server.model.lerobot_type.locate import CheckpointError, resolve_checkpoint
from cofact_server.model.lerobot_type.processor_cofact_pi05 import load_tokenizer, make_processors
from cofact_server.model.lerobot_type.state_tokens import init_state_tokens, number_token_ids
from cofact_server.model.method.ccr import CCRSettings
from cofact_server.model.method.prompt_mask import task_token_mask

_construction_lock = threading.Lock()
# what fine-tuning from a checkpoint reads besides its config: the weights and lerobot's processor pipelines
CHECKPOINT_NEEDS = ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")


def checkpoint_to_load(spec) -> Path:
    """The local directory of a checkpoint to load (a folder, a bundled name, a hub id: cached, or fetched where the
    hub is reachable) holding CHECKPOINT_NEEDS; else CheckpointError, which lerobot's tools end with in one line."""
    from cofact_client.lerobot_notes import end_in_one_line

    end_in_one_line("checkpoint", lambda exc: isinstance(exc, CheckpointError), lambda exc: " ".join(str(exc).split()))
    path = resolve_checkpoint(spec)
    missing = [name for name in CHECKPOINT_NEEDS if not (path / name).is_file()]
    if missing:
        raise CheckpointError(f"{spec}: {', '.join(missing)} missing in {path}; a checkpoint to load or fine-tune "
                              "from is a lerobot policy folder with its weights and processor files")
    return path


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


class CofactPI05Policy(PI05Policy):
    """lerobot's PI05Policy built at the configured dimensions (inference runs through CofactPI05)."""

    config_class = CofactPI05Config
    name = "cofact_pi05"
    compact_prefix = True  # the training forward's prefix without empty cameras and prompt padding (prefix_layout.py)

    def __init__(self, config: CofactPI05Config, **kwargs):
        with pi05_dimensions(config.dimensions()):
            super().__init__(config, **kwargs)
        self._tokenizer = None
        if config.state_token_init == "ordinal":  # a from-scratch start; a save's weights overwrite it on loading
            init_state_tokens(self.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens,
                              number_token_ids(self.tokenizer))

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """lerobot's loader (lerobot-train's --policy.pretrained_path, --policy.path), once the checkpoint is known
        to be there: lerobot's own builds the whole model first, then returns it with random weights when
        model.safetensors cannot be had, or fails later on the processor files. A checkpoint that is not there (a
        hub id offline and not cached, a folder without its files) is one line at once, as `cofact-serve --check`
        says it."""
        return super().from_pretrained(checkpoint_to_load(pretrained_name_or_path), *args, **kwargs)

    def predict_action_chunk(self, batch: dict[str, Any], noise: torch.Tensor | None = None,
                             **kwargs) -> torch.Tensor:
        """Action chunks for a preprocessed batch (lerobot's own loops: lerobot-eval, lerobot-record, the async
        server), run by CofactVLA's counterfactual engine with the config's intervention (cofact_mode at the strengths
        cofact_gamma and cofact_beta). Mode none is lerobot's pi0.5, the same noise drawn the same way."""
        if kwargs:  # lerobot's real-time chunking arguments: its own path
            return super().predict_action_chunk(batch, noise=noise, **kwargs)
        self.eval()
        c = self.config
        images, img_masks = self._preprocess_images(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        b = tokens.shape[0]
        if noise is None:  # drawn as lerobot's sample_actions draws it
            noise = self.model.sample_noise((b, c.chunk_size, c.max_action_dim), tokens.device)
        task_masks = task_token_mask(self.tokenizer, list(batch["task"]), tokens.shape[1],
                                     expected_ids=tokens).to(tokens.device)
        params = [c.cofact_params()] * b
        prepared = PreparedBatch(images, img_masks, tokens, masks.bool(), task_masks)
        with torch.no_grad():
            actions = self.engine.sample_actions(prepared, params, noise=noise)
        return actions[:, :, : c.output_features[ACTION].shape[0]]

    def ccr_settings(self) -> CCRSettings:
        """The CCR settings this policy's config declares, the unset ones scaled to its backbone."""
        return self.config.ccr_settings(backbone_depth(self.model), backbone_head_dim(self.model))

    @property
    def engine(self):
        """CofactVLA's batched engine over this policy's model (made on first use)."""
        if getattr(self, "_engine", None) is None:
            pre, post = make_processors(self.config, None, self.tokenizer)
            self._engine = CofactPI05(LoadedPolicy(self, pre, post, Path(self.config.pretrained_path or "."),
                                                   ccr_settings=self.ccr_settings()))
        return self._engine

    @property
    def tokenizer(self):
        """The prompt tokenizer, for the task span the counterfactual branch masks out."""
        if self._tokenizer is None:
            self._tokenizer = load_tokenizer(self.config)
        return self._tokenizer

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[torch.Tensor, dict]:
        """lerobot's pi0.5 flow-matching loss, with language dropout, camera dropout and CCR when training."""
        c = self.config
        ccr_on = c.train_ccr and c.ccr_strength > 0
        if not self.training or (not ccr_on and c.language_dropout == 0 and c.camera_dropout == 0):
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
        # after compaction, so every camera stays laid out; drawn only when on, so a run without it keeps its draws
        blind = (torch.rand(b, device=tokens.device) < c.camera_dropout if c.camera_dropout > 0
                 else torch.zeros(b, dtype=torch.bool, device=tokens.device))
        img_masks = [m & ~blind for m in img_masks]
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(b, actions.device)
        if not ccr_on:
            losses = self.model.forward(images, img_masks, tokens, masks, actions, noise, time)
        else:
            losses = self._ccr_loss(images, img_masks, tokens, masks, task_masks, actions, noise, time)
        losses = losses[:, :, : c.output_features[ACTION].shape[0]]
        loss_dict = {"loss_per_dim": losses.mean(dim=[0, 1]).detach().cpu().numpy().tolist(),
                     "language_dropped": float(dropped.float().mean()), "cameras_dropped": float(blind.float().mean())}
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
                             torch.full((b,), self.config.ccr_strength, device=dev),
                             self.ccr_settings())
        pad_masks, cache = prefix_with_counterfactual(self.model, images, img_masks, tokens, masks, task_masks, rows,
                                                      ccr_request=request)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        v_t = self.model.denoise_step(prefix_pad_masks=pad_masks[:b], past_key_values=select_rows(cache, rows),
                                      x_t=x_t, timestep=time)
        return F.mse_loss(noise - actions, v_t, reduction="none")


