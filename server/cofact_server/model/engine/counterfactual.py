"""The counterfactual branch on lerobot's pi0.5, shared by inference (engine/cofact_pi05.py) and training
(lerobot_type/modeling_cofact_pi05.py): one backbone pass over factual and task-masked rows, with CCR on the factual
rows' K/V at the chosen layers, either inside that pass or on its KV cache afterwards.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from transformers import DynamicCache

from cofact_server.model.method import ccr
from cofact_server.model.method.ccr import CCRSettings, default_ccr_layers, default_ccr_top_k


@dataclass
class CCRRequest:
    """What CCR does in one prefix pass: clean `factual_rows` against `counterfactual_rows` (the same samples with
    the task masked) with per-row strength beta, at the layers and placement of `settings`."""

    factual_rows: torch.Tensor
    counterfactual_rows: torch.Tensor
    beta: torch.Tensor
    settings: CCRSettings
    # Wraps each eigen-solve (the engine's profiler); inside the pass for the forward placement.
    timed: Callable[[], AbstractContextManager] = nullcontext


def _language_model(model):
    return model.paligemma_with_expert.paligemma.model.language_model


def backbone_depth(model) -> int:
    return len(_language_model(model).layers)


def backbone_dtype(model) -> torch.dtype:
    return _language_model(model).layers[0].self_attn.q_proj.weight.dtype


def backbone_head_dim(model) -> int:
    return int(_language_model(model).config.head_dim)


def default_ccr_settings(model) -> CCRSettings:
    """CCR at the paper's footprint, scaled to the model's depth and head_dim."""
    return CCRSettings(default_ccr_layers(backbone_depth(model)), default_ccr_top_k(backbone_head_dim(model)))


def prefix_with_counterfactual(model, images, image_masks, tokens: torch.Tensor, token_masks: torch.Tensor,
                               task_masks: torch.Tensor, cf_of: list[int], attention: str = "sdpa",
                               ccr_request: CCRRequest | None = None, cf_index: torch.Tensor | None = None
                               ) -> tuple[torch.Tensor, DynamicCache]:
    """Embed the B prefixes once, append the rows `cf_of` again with their task tokens masked out of
    attention (state and scaffold kept), and fill the KV cache of all B + len(cf_of) rows in one pass,
    with CCR as `ccr_request` says (row indices into that B + len(cf_of)). `cf_index`: cf_of already on the
    device (made while the batch was prepared, so the pass makes no host-to-device copy of its own)."""
    embs, pad_masks, att_masks = model.embed_prefix(images, image_masks, tokens, token_masks)
    if cf_of:
        idx = cf_index if cf_index is not None else torch.tensor(cf_of, dtype=torch.long, device=pad_masks.device)
        cf_pad = pad_masks[idx].clone()
        n_lang = tokens.shape[1]  # language tokens close the prefix
        cf_pad[:, -n_lang:] &= ~task_masks[idx]
        embs = torch.cat([embs, embs[idx]])
        pad_masks = torch.cat([pad_masks, cf_pad])
        att_masks = torch.cat([att_masks, att_masks[idx]])
    # Additive, finite and in the backbone's dtype: CUDA's memory-efficient SDPA kernel (the one a mask selects)
    # refuses a float32 mask for bfloat16 queries, and a boolean one would leave padded and empty-camera query rows
    # with every key at -inf (NaN).
    att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks), dtype=backbone_dtype(model))
    position_ids = torch.cumsum(pad_masks, dim=1) - 1
    _language_model(model).config._attn_implementation = attention  # noqa: SLF001
    in_forward = ccr_request is not None and ccr_request.settings.placement == "forward"
    cache = CCRInForwardCache(pad_masks, ccr_request) if in_forward else DynamicCache()
    model.paligemma_with_expert.forward(attention_mask=att_4d, position_ids=position_ids, past_key_values=cache,
                                        inputs_embeds=[embs, None], use_cache=True)
    if in_forward:  # a plain cache from here on: the action expert's own K/V must not be cleaned
        cache = DynamicCache(tuple((layer.keys, layer.values) for layer in cache.layers))
    elif ccr_request is not None:
        clean_cache(cache, pad_masks, ccr_request)
    return pad_masks, cache


def clean_kv(kv: list[tuple[torch.Tensor, torch.Tensor]], pad_masks: torch.Tensor,
             request: CCRRequest) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """CCR on the factual rows of some layers' (K, V) [rows, kv-heads, P, d], in one batched eigen-solve.

    Returns new tensors (nothing is written into the inputs), so this also runs inside a training graph;
    the bias basis is a statistic of the batch and carries no gradient (eigh's is unstable there).
    """
    f_rows, cf_rows, s = request.factual_rows, request.counterfactual_rows, request.settings
    heads = kv[0][0].shape[1]
    factual, counterfactual = stacked_kv(kv, f_rows), stacked_kv(kv, cf_rows)
    with request.timed():
        basis = ccr.counterfactual_bias_basis(factual.detach(), counterfactual.detach(), pad_masks[f_rows],
                                              pad_masks[cf_rows], top_k=s.top_k, eps=s.eps, eps_mode=s.eps_mode,
                                              solver=s.solver)
        clean = ccr.remove_bias(factual, basis, request.beta[:, None])
    out = []
    for j, (k, v) in enumerate(kv):
        ck = clean[:, (2 * j) * heads:(2 * j + 1) * heads]
        cv = clean[:, (2 * j + 1) * heads:(2 * j + 2) * heads]
        out.append((k.index_copy(0, f_rows, ck.to(k.dtype)), v.index_copy(0, f_rows, cv.to(v.dtype))))
    return out


def stacked_kv(kv: list[tuple[torch.Tensor, torch.Tensor]], rows: torch.Tensor) -> torch.Tensor:
    """Some rows of some layers' (K, V), as one [S, layers*2*kv-heads, P, d] batch of CCR groups."""
    return torch.cat([t[rows] for pair in kv for t in pair], dim=1)


def clean_cache(cache: DynamicCache, pad_masks: torch.Tensor, request: CCRRequest) -> None:
    """The "cache" placement: CCR on the filled cache's K/V at the chosen layers (their tensors are replaced)."""
    layers = [cache.layers[layer] for layer in request.settings.layers]
    cleaned = clean_kv([(layer.keys, layer.values) for layer in layers], pad_masks, request)
    for layer, (k, v) in zip(layers, cleaned):
        layer.keys, layer.values = k, v


class CCRInForwardCache(DynamicCache):
    """The "forward" placement, on transformers' own attention: GemmaAttention hands each layer's new K (post-RoPE)
    and V to `update` and attends to what it returns, so cleaning them here, at the chosen layers, is cleaning them
    before that layer's attention; later layers and the cache see the result."""

    def __init__(self, pad_masks: torch.Tensor, request: CCRRequest):
        super().__init__()
        self._pad_masks, self._request = pad_masks, request
        self._layers = frozenset(request.settings.layers)

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, layer_idx: int, *args, **kwargs):
        if layer_idx in self._layers:
            [(key_states, value_states)] = clean_kv([(key_states, value_states)], self._pad_masks, self._request)
        return super().update(key_states, value_states, layer_idx, *args, **kwargs)


def select_rows(cache: DynamicCache, rows: list[int] | torch.Tensor) -> DynamicCache:
    idx = torch.as_tensor(rows, dtype=torch.long, device=cache.layers[0].keys.device)
    return DynamicCache(tuple((layer.keys[idx], layer.values[idx]) for layer in cache.layers))
