"""CofactPI05: lerobot's pi0.5 with a language-masked counterfactual branch, CCR and OPG.

One call serves a batch of B requests, each with its own CofactParams:
  prefix: the vision tower and embeddings run once for the B observations; the prefix rows of
          the requests that need a counterfactual are repeated with their task tokens masked
          out of attention (state tokens kept), and one backbone pass fills the KV cache of all rows.
  CCR:    for requests with beta > 0, the factual rows' K/V at the chosen layers are cleaned of
          the positive eigenspace of Cov(counterfactual) - Cov(factual); counterfactual rows stay.
          Placement "forward" cleans inside the backbone pass (later layers see it), "cache" after it.
  Euler:  the action expert runs on the factual rows plus the counterfactual rows of requests
          with an action-level mode; their velocities are combined per request (OPG, CFG, ...).
Requests with mode "none" and beta 0 add no rows at all.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import resize_with_pad_torch
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from transformers import DynamicCache

from cofact_server.model import guidance
from cofact_server.model.checkpoint import LoadedPolicy
from cofact_server.model.counterfactual import (CCRRequest, CCRSettings, backbone_depth, backbone_head_dim,
                                         default_ccr_settings, prefix_with_counterfactual, select_rows)
from cofact_server.model.lerobot_policy import CofactPI05Config
from cofact_server.model.params import MODE_CODES, CofactParams
from cofact_server.model.prompt_mask import task_token_mask

log = logging.getLogger(__name__)

# lerobot runs the prefix with eager attention; SDPA gives the same result (to ~1e-6 in float32) at a
# fraction of the memory traffic, which is what makes batching pay off. "eager" stays available.
PREFIX_ATTENTION = ("sdpa", "eager")


@dataclass
class PreparedBatch:
    """Model inputs for B requests, after lerobot's preprocessing."""

    images: list[torch.Tensor]
    image_masks: list[torch.Tensor]
    tokens: torch.Tensor
    token_masks: torch.Tensor
    task_masks: torch.Tensor  # [B, L] True on the task span of each prompt

    def __len__(self) -> int:
        return self.tokens.shape[0]


@dataclass
class StepTimings:
    """Where the last call spent its time (filled only when profiling, since it synchronises)."""

    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + dt


class CofactPI05:
    def __init__(self, loaded: LoadedPolicy, ccr_settings: CCRSettings | None = None,
                 prefix_attention: str = "sdpa"):
        if prefix_attention not in PREFIX_ATTENTION:
            raise ValueError(f"prefix_attention must be one of {PREFIX_ATTENTION}, got {prefix_attention!r}")
        self.prefix_attention = prefix_attention
        self.loaded = loaded
        self.policy = loaded.policy
        self.model = loaded.policy.model
        self.config = loaded.policy.config
        self.depth = backbone_depth(self.model)
        if ccr_settings is None:
            c = self.config
            if isinstance(c, CofactPI05Config):
                ccr_settings = c.ccr_settings(self.depth, backbone_head_dim(self.model))
            else:
                ccr_settings = default_ccr_settings(self.model)
        self.ccr = ccr_settings.check_depth(self.depth)
        self.action_dim = self.config.output_features[ACTION].shape[0]
        self.device = next(self.policy.parameters()).device
        self.profile = False
        self.timings = StepTimings()
        self._fresh_noise = torch.Generator(device="cpu").manual_seed(int(time.time_ns()) & 0xFFFF_FFFF)

    # ---------------------------------------------------------------- inputs
    @property
    def image_keys(self) -> list[str]:
        return list(self.config.image_features)

    @property
    def state_dim(self) -> int:
        return self.config.input_features[OBS_STATE].shape[0]

    def prepare(self, observations: Sequence[Mapping[str, Any]]) -> PreparedBatch:
        """Run lerobot's preprocessing on B observations (feature-keyed tensors/arrays plus "task").

        Images are [3, H, W] float in [0, 1] or [H, W, 3] uint8; state is [state_dim]. A camera the
        observations leave out is an empty camera: lerobot's _preprocess_images pads and masks it.
        """
        batch: dict[str, Any] = {}
        for key in self.image_keys:
            fed = [key in o for o in observations]
            if any(fed) and not all(fed):
                raise ValueError(f"{key}: present in some observations of the batch and not in others")
            if all(fed):
                batch[key] = torch.stack([_image_tensor(o[key], self.config.image_resolution) for o in observations])
        batch[OBS_STATE] = torch.stack([torch.as_tensor(np.asarray(o[OBS_STATE], dtype=np.float32))
                                        for o in observations])
        batch["task"] = [str(o["task"]) for o in observations]
        processed = self.loaded.preprocessor(batch)
        images, image_masks = self.policy._preprocess_images(processed)  # noqa: SLF001
        tokens = processed[OBS_LANGUAGE_TOKENS]
        task_masks = task_token_mask(self.loaded.tokenizer, processed["task"], tokens.shape[1], expected_ids=tokens)
        return PreparedBatch(images, image_masks, tokens, processed[OBS_LANGUAGE_ATTENTION_MASK],
                             task_masks.to(tokens.device))

    def noise_for(self, params: Sequence[CofactParams]) -> torch.Tensor:
        """Each request's own noise: from its seed when given, so batch-mates cannot change it."""
        shape = (self.config.chunk_size, self.config.max_action_dim)
        rows = []
        for p in params:
            gen = torch.Generator(device="cpu").manual_seed(p.seed) if p.seed is not None else self._fresh_noise
            rows.append(torch.randn(shape, generator=gen, dtype=torch.float32))
        return torch.stack(rows).to(self.device)

    # ---------------------------------------------------------------- the model
    @torch.no_grad()
    def sample_actions(self, batch: PreparedBatch, params: Sequence[CofactParams],
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised, padded action chunks [B, chunk, max_action_dim] for B requests."""
        if len(params) != len(batch):
            raise ValueError(f"{len(params)} parameter sets for {len(batch)} observations")
        self.timings = StepTimings()
        noise = self.noise_for(params) if noise is None else noise
        b = len(batch)
        cf_of = [i for i, p in enumerate(params) if p.needs_counterfactual]
        with self._timed("prefix"):  # includes "ccr"
            pad_masks, cache = self._prefix(batch, cf_of, self._ccr_request(b, cf_of, params))
        guided = [i for i in cf_of if params[i].guides_actions]
        keep = list(range(b)) + [b + cf_of.index(i) for i in guided]
        if len(keep) < pad_masks.shape[0]:  # counterfactual rows only CCR needed
            pad_masks, cache = pad_masks[keep], select_rows(cache, keep)
        guided_idx = torch.tensor(guided, dtype=torch.long, device=self.device)
        modes = torch.tensor([MODE_CODES[params[i].mode] for i in guided], device=self.device)
        gammas = torch.tensor([params[i].gamma for i in guided], dtype=torch.float32, device=self.device)

        def velocity(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            x_all = torch.cat([x_t, x_t[guided_idx]]) if guided else x_t
            v = self.model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_all,
                                        timestep=t[:1].expand(x_all.shape[0]))
            if not guided:
                return v
            v_cond = v[:b]
            out = v_cond.clone()
            out[guided_idx] = guidance.guided_velocity(v_cond[guided_idx], v[b:], modes, gammas, self.action_dim)
            return out

        with self._timed("denoise"):
            return euler_integrate(velocity, noise, self.config.num_inference_steps)

    def _prefix(self, batch: PreparedBatch, cf_of: list[int],
                ccr_request: CCRRequest | None = None) -> tuple[torch.Tensor, DynamicCache]:
        return prefix_with_counterfactual(self.model, batch.images, batch.image_masks, batch.tokens,
                                          batch.token_masks, batch.task_masks, cf_of, self.prefix_attention,
                                          ccr_request)

    def _ccr_request(self, b: int, cf_of: list[int], params: Sequence[CofactParams]) -> CCRRequest | None:
        """CCR for the requests with beta > 0: row i against its counterfactual row b + cf_of.index(i)."""
        cleaned = [i for i in cf_of if params[i].beta > 0]
        if not cleaned:
            return None
        dev = self.device
        return CCRRequest(torch.tensor(cleaned, dtype=torch.long, device=dev),
                          torch.tensor([b + cf_of.index(i) for i in cleaned], dtype=torch.long, device=dev),
                          torch.tensor([params[i].beta for i in cleaned], dtype=torch.float32, device=dev),
                          self.ccr, timed=lambda: self._timed("ccr"))

    # ---------------------------------------------------------------- end to end
    def predict(self, observations: Sequence[Mapping[str, Any]], params: Sequence[CofactParams]) -> np.ndarray:
        """Unnormalised action chunks [B, chunk, action_dim] (float32) for B observations."""
        batch = self.prepare(observations)
        actions = self.sample_actions(batch, params)[:, :, : self.action_dim]
        with self._timed("postprocess"):
            out = self.loaded.postprocessor(actions)
        return out.float().cpu().numpy()

    def _timed(self, name: str):
        return _Timer(self, name)


class _Timer:
    def __init__(self, engine: CofactPI05, name: str):
        self.engine, self.name = engine, name

    def __enter__(self):
        if self.engine.profile:
            _sync(self.engine.device)
            self.start = time.perf_counter()

    def __exit__(self, *exc):
        if self.engine.profile:
            _sync(self.engine.device)
            self.engine.timings.add(self.name, time.perf_counter() - self.start)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _image_tensor(image: Any, resolution: tuple[int, int]) -> torch.Tensor:
    """[3, H, W] float32 in [0, 1] from a uint8 [H, W, 3] array or a float [3, H, W] tensor/array.

    Resized with padding to the model's resolution here, one image at a time (exactly what lerobot
    does to a whole batch), so requests with different camera sizes can share a batch.
    """
    t = torch.as_tensor(np.array(image, copy=True))
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    if t.ndim == 3 and t.shape[-1] == 3 and t.shape[0] != 3:
        t = t.permute(2, 0, 1)
    t = t.float().contiguous()
    if tuple(t.shape[1:]) != tuple(resolution):
        t = resize_with_pad_torch(t[None], *resolution)[0]
    return t
