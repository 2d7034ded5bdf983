"""The counterfactual branch on lerobot's pi0.5, shared by inference (model.py) and training
(lerobot_policy.py): one backbone pass over factual and task-masked rows, and CCR on its KV cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from transformers import DynamicCache

from cofact_server import ccr


@dataclass
class CCRSettings:
    layers: tuple[int, ...]
    top_k: int = 16
    eps: float = 1e-3
    solver: str = "eigh"

    def check_depth(self, depth: int) -> "CCRSettings":
        bad = [layer for layer in self.layers if not 0 <= layer < depth]
        if bad:
            raise ValueError(f"CCR layers {bad} do not exist in a {depth}-layer backbone")
        return self


def default_ccr_layers(depth: int) -> tuple[int, ...]:
    """The paper's layers 15 and 16 of pi0.5's 18; the last two for a shallower backbone."""
    return (15, 16) if depth == 18 else (depth - 2, depth - 1)


def backbone_depth(model) -> int:
    return len(model.paligemma_with_expert.paligemma.model.language_model.layers)


def prefix_with_counterfactual(model, images, image_masks, tokens: torch.Tensor, token_masks: torch.Tensor,
                               task_masks: torch.Tensor, cf_of: list[int],
                               attention: str = "sdpa") -> tuple[torch.Tensor, DynamicCache]:
    """Embed the B prefixes once, append the rows `cf_of` again with their task tokens masked out of
    attention (state and scaffold kept), and fill the KV cache of all B + len(cf_of) rows in one pass."""
    embs, pad_masks, att_masks = model.embed_prefix(images, image_masks, tokens, token_masks)
    if cf_of:
        idx = torch.tensor(cf_of, dtype=torch.long, device=pad_masks.device)
        cf_pad = pad_masks[idx].clone()
        n_lang = tokens.shape[1]  # language tokens close the prefix
        cf_pad[:, -n_lang:] &= ~task_masks[idx]
        embs = torch.cat([embs, embs[idx]])
        pad_masks = torch.cat([pad_masks, cf_pad])
        att_masks = torch.cat([att_masks, att_masks[idx]])
    att_4d = prepare_attention_masks_4d(make_att_2d_masks(pad_masks, att_masks))
    position_ids = torch.cumsum(pad_masks, dim=1) - 1
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = attention  # noqa: SLF001
    _, cache = model.paligemma_with_expert.forward(attention_mask=att_4d, position_ids=position_ids,
                                                   past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    return pad_masks, cache


def clean_cache(cache: DynamicCache, pad_masks: torch.Tensor, factual_rows: torch.Tensor,
                counterfactual_rows: torch.Tensor, beta: torch.Tensor, settings: CCRSettings) -> None:
    """CCR on the factual rows' K/V at the chosen layers (one batched eigen-solve).

    The cache's tensors are replaced, not written into, so this also runs inside a training graph;
    the bias basis is a statistic of the batch and carries no gradient (eigh's is unstable there).
    """
    layers = [cache.layers[layer] for layer in settings.layers]
    tensors = [t for layer in layers for t in (layer.keys, layer.values)]
    heads = tensors[0].shape[1]
    factual = torch.cat([t[factual_rows] for t in tensors], dim=1)  # [S, layers*2*heads, P, d]
    counterfactual = torch.cat([t[counterfactual_rows] for t in tensors], dim=1)
    basis = ccr.counterfactual_bias_basis(factual.detach(), counterfactual.detach(), pad_masks[factual_rows],
                                          pad_masks[counterfactual_rows], top_k=settings.top_k, eps=settings.eps,
                                          solver=settings.solver)
    clean = ccr.remove_bias(factual, basis, beta[:, None])
    for j, layer in enumerate(layers):
        k = clean[:, (2 * j) * heads:(2 * j + 1) * heads]
        v = clean[:, (2 * j + 1) * heads:(2 * j + 2) * heads]
        layer.keys = layer.keys.index_copy(0, factual_rows, k.to(layer.keys.dtype))
        layer.values = layer.values.index_copy(0, factual_rows, v.to(layer.values.dtype))


def select_rows(cache: DynamicCache, rows: list[int] | torch.Tensor) -> DynamicCache:
    idx = torch.as_tensor(rows, dtype=torch.long, device=cache.layers[0].keys.device)
    return DynamicCache(tuple((layer.keys[idx], layer.values[idx]) for layer in cache.layers))
