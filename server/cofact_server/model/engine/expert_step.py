"""The action expert's denoise step against a prefix cache that is written once per batch.

lerobot's `PI05Pytorch.denoise_step` clones the whole prefix cache at every Euler step, and the
transformers cache then concatenates the action tokens' K/V onto it (twice: K and V). Here each
layer's K/V live in one buffer [R, K, P + L, d]: the prefix part is filled once per batch, and a step
rewrites only the L action-token slots. The step runs lerobot's own modules (the expert's
projections, norms, MLPs, rotary embedding, action projections) in the order of
PiGemmaDecoderLayer.forward; what depends only on the timestep (the time MLP and every adaRMS
modulation) is computed once per engine for the fixed Euler schedule.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding
from lerobot.policies.pi_gemma import _gated_residual
from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

from cofact_server.model.engine.expert_attention import additive_key_mask, eager_attention, grouped_sdpa


@dataclass
class StaticPrefixCache:
    """Per layer, K and V [R, K, P + L, d]: the prefix written once, the last L slots the action tokens'."""

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    key_mask: torch.Tensor  # [R, P + L] bool
    additive_mask: torch.Tensor  # [R, 1, 1, P + L], for eager attention
    cos: torch.Tensor  # [R, L, d] rotary tables of the action tokens' positions
    sin: torch.Tensor

    @property
    def prefix_len(self) -> int:
        return self.keys[0].shape[2] - self.cos.shape[1]

    @property
    def rows(self) -> int:
        return self.key_mask.shape[0]


@dataclass
class StepConditioning:
    """What one Euler step's timestep sets: per expert layer the (1 + scale, shift, gate) of its two adaRMS norms,
    and (1 + scale, shift) of the final norm; each [1, 1, width], broadcast over rows."""

    layers: list[tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]]
    final: tuple[torch.Tensor, ...]


def _modulation(norm, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    scale, shift, gate = norm.dense(cond)[:, None, :].chunk(3, dim=-1)
    return 1 + scale.float(), shift.float(), gate


def _modulated_norm(norm, x: torch.Tensor, one_plus_scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """PiGemmaRMSNorm.forward with its dense(cond) done beforehand."""
    return (norm._norm(x) * one_plus_scale + shift).to(x.dtype)  # noqa: SLF001


class ExpertStep:
    """One velocity evaluation of pi0.5's action expert, built on lerobot's PI05Pytorch modules."""

    def __init__(self, model, attention: str = "sdpa"):
        self.model = model
        self.expert = model.paligemma_with_expert.gemma_expert.model
        self.layers = list(self.expert.layers)
        self.chunk = model.config.chunk_size
        self.attention = attention
        self.dtype = self.layers[0].self_attn.q_proj.weight.dtype
        self._conditioning: dict[int, list[StepConditioning]] = {}  # per number of Euler steps

    # ------------------------------------------------------------ once per engine
    @staticmethod
    def timesteps(steps: int) -> list[float]:
        """lerobot's Euler schedule (flow_matching.euler_integrate): t = 1 + k dt, dt = -1 / steps."""
        dt = -1.0 / steps
        return [1.0 + k * dt for k in range(steps)]

    @torch.no_grad()
    def conditioning(self) -> list[StepConditioning]:
        """Per Euler step, the time MLP's adaRMS condition pushed through every norm's dense layer (computed once
        for the configured number of steps)."""
        steps = self.model.config.num_inference_steps
        if steps not in self._conditioning:
            m, device = self.model, self.model.action_in_proj.weight.device
            t = torch.tensor(self.timesteps(steps), dtype=torch.float32, device=device)
            emb = create_sinusoidal_pos_embedding(t, m.action_in_proj.out_features, min_period=m.config.min_period,
                                                  max_period=m.config.max_period, device=device).type(t.dtype)
            cond = F.silu(m.time_mlp_out(F.silu(m.time_mlp_in(emb))))  # [steps, width], as embed_suffix
            self._conditioning[steps] = [
                StepConditioning([(_modulation(layer.input_layernorm, c),
                                   _modulation(layer.post_attention_layernorm, c)) for layer in self.layers],
                                 _modulation(self.expert.norm, c)[:2])
                for c in cond[:, None, :].unbind(0)]
        return self._conditioning[steps]

    # ------------------------------------------------------------ once per batch
    def allocate(self, rows: int, prefix_len: int, device: torch.device) -> StaticPrefixCache:
        attn = self.layers[0].self_attn
        kv_heads = attn.k_proj.out_features // attn.head_dim
        shape = (rows, kv_heads, prefix_len + self.chunk, attn.head_dim)
        zeros = [torch.zeros(shape, dtype=self.dtype, device=device) for _ in range(2 * len(self.layers))]
        mask = torch.zeros(rows, prefix_len + self.chunk, dtype=torch.bool, device=device)
        table = torch.zeros(rows, self.chunk, attn.head_dim, dtype=self.dtype, device=device)
        return StaticPrefixCache(zeros[0::2], zeros[1::2], mask, additive_key_mask(mask), table, table.clone())

    @torch.no_grad()
    def fill(self, static: StaticPrefixCache, cache, pad_masks: torch.Tensor) -> None:
        """Write a filled backbone cache (rows [n, ...]) into the first n rows of `static`: the one copy per batch.
        Rows past n keep an empty prefix (their action tokens see only themselves)."""
        n, p = pad_masks.shape
        for layer, k, v in zip(cache.layers, static.keys, static.values):
            k[:n, :, :p].copy_(layer.keys)
            v[:n, :, :p].copy_(layer.values)
        static.key_mask[:n, :p].copy_(pad_masks)
        static.key_mask[n:, :p] = False
        static.key_mask[:, p:] = True
        static.additive_mask.copy_(additive_key_mask(static.key_mask, static.additive_mask.dtype))
        offsets = torch.zeros(static.rows, dtype=torch.long, device=pad_masks.device)
        offsets[:n] = pad_masks.sum(-1)
        positions = offsets[:, None] + torch.arange(self.chunk, device=pad_masks.device)  # as lerobot's denoise_step
        cos, sin = self.expert.rotary_emb(static.cos, positions)
        static.cos.copy_(cos)
        static.sin.copy_(sin)

    # ------------------------------------------------------------ once per Euler step
    def velocity(self, x_t: torch.Tensor, step: StepConditioning, static: StaticPrefixCache) -> torch.Tensor:
        """v_t [R, L, max_action_dim] float32 for the noisy actions x_t [R, L, max_action_dim] (float32)."""
        p = static.prefix_len
        h = self.model.action_in_proj(x_t).to(self.dtype)
        for layer, (pre, post), keys, values in zip(self.layers, step.layers, static.keys, static.values):
            attn = layer.self_attn
            shape = (*h.shape[:-1], -1, attn.head_dim)
            normed = _modulated_norm(layer.input_layernorm, h, *pre[:2])
            q = attn.q_proj(normed).view(shape).transpose(1, 2)
            k = attn.k_proj(normed).view(shape).transpose(1, 2)
            v = attn.v_proj(normed).view(shape).transpose(1, 2)
            q, k = apply_rotary_pos_emb(q, k, static.cos, static.sin)
            keys[:, :, p:].copy_(k)  # the only cache write of the step
            values[:, :, p:].copy_(v)
            if self.attention == "sdpa":
                out = grouped_sdpa(q, keys, values, static.key_mask, attn.scaling)
            else:
                out = eager_attention(attn, q, keys, values, static.additive_mask, attn.scaling)
            h = _gated_residual(h, attn.o_proj(out.to(attn.o_proj.weight.dtype)), pre[2].to(h.dtype))
            normed = _modulated_norm(layer.post_attention_layernorm, h, *post[:2])
            h = _gated_residual(h, layer.mlp(normed), post[2].to(h.dtype))
        final = _modulated_norm(self.expert.norm, h, *step.final)
        return self.model.action_out_proj(final[:, -self.chunk:].to(torch.float32))
