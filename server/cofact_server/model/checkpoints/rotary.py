"""Rotary frequencies in float32 whatever the model's dtype.

lerobot's bfloat16 cast (`to_bfloat16_for_selected_params`: `self.to(torch.bfloat16)`) also casts the
non-persistent rotary `inv_freq` buffers of the backbone and the expert. transformers' rotary embedding computes its
angles in float32 from that table, so a bfloat16 table puts every angle off by up to 2^-8 of itself: 0.75 rad at
position 544 at head_dim 256. The table is recomputed here, in float32, from the module's own config.
"""

from __future__ import annotations

import torch
from torch import nn
from transformers.modeling_rope_utils import ROPE_INIT_FUNCTIONS


def rotary_modules(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """Every rotary embedding of the model (a module holding an `inv_freq` buffer)."""
    return [(name, m) for name, m in model.named_modules() if isinstance(getattr(m, "inv_freq", None), torch.Tensor)]


def keep_rotary_float32(model: nn.Module) -> int:
    """Recompute each rotary module's `inv_freq` (and `original_inv_freq`) in float32 on its device, from its
    config as its constructor did; returns how many modules were changed."""
    changed = 0
    for _, module in rotary_modules(model):
        if module.inv_freq.dtype == torch.float32:
            continue
        device = module.inv_freq.device
        rope = getattr(module, "rope_type", "default")
        init = type(module).compute_default_rope_parameters if rope == "default" else ROPE_INIT_FUNCTIONS[rope]
        inv_freq, _ = init(module.config, device)  # as the module's constructor computes it
        module.register_buffer("inv_freq", inv_freq.to(device=device, dtype=torch.float32), persistent=False)
        if isinstance(getattr(module, "original_inv_freq", None), torch.Tensor):
            module.register_buffer("original_inv_freq", module.inv_freq.clone(), persistent=False)
        changed += 1
    return changed
