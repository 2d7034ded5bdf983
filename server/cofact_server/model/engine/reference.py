"""The reference path: CofactPI05 as it ran before the hot-path work, on lerobot's own sampling code.

Kept callable so the fast path is compared against it (tests, bench/bench_model.py --compare):
images converted and resized one at a time, lerobot's preprocessor (tokenising the prompt) and a
second tokenisation for the task span; then lerobot's `denoise_step` (a copy of the prefix cache at
every step, eager expert attention) inside lerobot's `euler_integrate`, with guidance applied to the
guided rows by index (one nonzero per mode and step).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import resize_with_pad_torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

from cofact_server.model.engine.counterfactual import select_rows
from cofact_server.model.engine.preparation import ModelInputs
from cofact_server.model.method import guidance
from cofact_server.model.method.prompt_mask import task_token_mask
from cofact_server.model.params import MODE_CODES, CofactParams


def reference_prepare(engine, observations: Sequence[Mapping[str, Any]]) -> ModelInputs:
    """lerobot's preprocessing of B observations, one image at a time, on the engine's own processors."""
    batch: dict[str, Any] = {}
    for key in engine.image_keys:
        fed = [key in o for o in observations]
        if any(fed) and not all(fed):
            raise ValueError(f"{key}: present in some observations of the batch and not in others")
        if all(fed):
            batch[key] = torch.stack([_image_tensor(o[key], engine.config.image_resolution) for o in observations])
    batch[OBS_STATE] = torch.stack([torch.as_tensor(np.asarray(o[OBS_STATE], dtype=np.float32))
                                    for o in observations])
    batch["task"] = [str(o["task"]) for o in observations]
    processed = engine.loaded.preprocessor(batch)
    images, image_masks = engine.policy._preprocess_images(processed)  # noqa: SLF001
    tokens = processed[OBS_LANGUAGE_TOKENS]
    task_masks = task_token_mask(engine.loaded.tokenizer, processed["task"], tokens.shape[1], expected_ids=tokens)
    return ModelInputs(images, image_masks, tokens, processed[OBS_LANGUAGE_ATTENTION_MASK],
                       task_masks.to(tokens.device))


@torch.no_grad()
def reference_sample_actions(engine, batch: ModelInputs, params: Sequence[CofactParams],
                             noise: torch.Tensor | None = None) -> torch.Tensor:
    """Normalised, padded action chunks [B, chunk, max_action_dim], by lerobot's denoise_step and euler_integrate."""
    noise = engine.noise_for(params) if noise is None else noise
    engine.timings.seconds.clear()
    b, dev = len(params), engine.device
    cf_of = [i for i, p in enumerate(params) if p.needs_counterfactual]
    with engine._timed("prefix"):  # noqa: SLF001  (includes "ccr")
        pad_masks, cache = engine._prefix(batch, cf_of, engine._ccr_request(b, cf_of, params))  # noqa: SLF001
    guided = [i for i in cf_of if params[i].guides_actions]
    keep = list(range(b)) + [b + cf_of.index(i) for i in guided]
    if len(keep) < pad_masks.shape[0]:
        pad_masks, cache = pad_masks[keep], select_rows(cache, keep)
    guided_idx = torch.tensor(guided, dtype=torch.long, device=dev)
    modes = torch.tensor([MODE_CODES[params[i].mode] for i in guided], device=dev)
    gammas = torch.tensor([params[i].gamma for i in guided], dtype=torch.float32, device=dev)
    model = engine.model

    def velocity(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x_all = torch.cat([x_t, x_t[guided_idx]]) if guided else x_t
        v = model.denoise_step(prefix_pad_masks=pad_masks, past_key_values=cache, x_t=x_all,
                               timestep=t[:1].expand(x_all.shape[0]))
        if not guided:
            return v
        out = v[:b].clone()
        out[guided_idx] = indexed_guided_velocity(v[:b][guided_idx], v[b:], modes, gammas, engine.action_dim)
        return out

    with engine._timed("denoise"):  # noqa: SLF001
        return euler_integrate(velocity, noise, engine.config.num_inference_steps)


def indexed_guided_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, mode: torch.Tensor, gamma: torch.Tensor,
                            action_dim: int, eps: float = 1e-6) -> torch.Tensor:
    """The per-mode dispatch by index (a nonzero and a host sync per mode), as guidance did before torch.where."""
    out = v_cond.clone()
    for m in guidance.GUIDANCE_MODES.values():
        if m.combine is None:
            continue
        idx = (mode == m.code).nonzero(as_tuple=True)[0]
        if idx.numel():
            out[idx, ..., :action_dim] = m.combine(v_cond[idx], v_uncond[idx], gamma[idx], action_dim,
                                                   eps)[..., :action_dim]
    return out


def reference_predict(engine, observations: Sequence[Mapping[str, Any]], params: Sequence[CofactParams]) -> np.ndarray:
    actions = reference_sample_actions(engine, reference_prepare(engine, observations), params)
    return engine.loaded.postprocessor(actions[:, :, : engine.action_dim]).float().cpu().numpy()


def _image_tensor(image: Any, resolution: tuple[int, int]) -> torch.Tensor:
    """[3, H, W] float32 in [0, 1] from a uint8 [H, W, 3] array or a float [3, H, W] tensor/array, resized alone."""
    t = torch.as_tensor(np.array(image, copy=True))
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    if t.ndim == 3 and t.shape[-1] == 3 and t.shape[0] != 3:
        t = t.permute(2, 0, 1)
    t = t.float().contiguous()
    if tuple(t.shape[1:]) != tuple(resolution):
        t = resize_with_pad_torch(t[None], *resolution)[0]
    return t
