"""Attention of the action tokens over [prefix cache; action tokens], for the expert's denoise step.

Pure tensor code. Queries are [R, H, L, d]; keys and values [R, K, P + L, d] with K key/value heads
(H = K * G query heads, head h reading kv head h // G, as transformers' repeat_kv); the key mask
[R, P + L] is True where a key may be attended to. pi0.5's action tokens all see the same keys
(the valid prefix and every action token), so one mask row serves every query.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from lerobot.utils.constants import OPENPI_ATTENTION_MASK_VALUE
from transformers.models.gemma.modeling_gemma import eager_attention_forward


def grouped_sdpa(query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, key_mask: torch.Tensor,
                 scaling: float) -> torch.Tensor:
    """SDPA with grouped-query semantics -> [R, L, H * d].

    The G query heads of a kv head are folded into the query length ([R, K, G * L, d]), so every
    backend sees plain multi-head attention over the K stored heads: no expanded K/V, and the scores
    stay inside the kernel in the inputs' dtype.
    """
    r, h, length, d = query.shape
    kv_heads = key.shape[1]
    q = query.reshape(r, kv_heads, (h // kv_heads) * length, d)
    out = F.scaled_dot_product_attention(q, key, value, attn_mask=key_mask[:, None, None, :], scale=scaling)
    return out.reshape(r, h, length, d).transpose(1, 2).reshape(r, length, h * d)


def additive_key_mask(key_mask: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[R, 1, 1, P + L]: 0 where attended, openpi's large negative elsewhere (what lerobot adds to eager scores)."""
    return torch.where(key_mask[:, None, None, :], 0.0, OPENPI_ATTENTION_MASK_VALUE).to(dtype)


def eager_attention(module: torch.nn.Module, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                    additive_mask: torch.Tensor, scaling: float) -> torch.Tensor:
    """transformers' eager attention, as lerobot's expert runs it (K/V expanded, float32 softmax) -> [R, L, H * d]."""
    out, _ = eager_attention_forward(module, query, key, value, additive_mask, scaling)
    return out.reshape(*out.shape[:2], -1)
