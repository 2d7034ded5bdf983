"""The dtype the SigLIP vision tower runs in.

lerobot keeps the vision tower and its projector in float32 even in a bfloat16 model, and casts
images to float32 before them; openpi runs them in bfloat16. set_vision_dtype casts both modules
and has the tower cast its input to match, so lerobot's embed_image runs unchanged around it.
"""

from __future__ import annotations

import torch


def vision_modules(model) -> tuple[torch.nn.Module, torch.nn.Module]:
    vlm = model.paligemma_with_expert.paligemma.model
    return vlm.vision_tower, vlm.multi_modal_projector


def _cast_pixels(module: torch.nn.Module, args: tuple) -> tuple:
    dtype = next(module.parameters()).dtype
    return (args[0].to(dtype), *args[1:]) if args and args[0].dtype != dtype else args


def set_vision_dtype(model, dtype: torch.dtype) -> torch.dtype:
    """Run the vision tower and projector of `model` (a PI05Pytorch) in `dtype`, in place; returns it."""
    tower, projector = vision_modules(model)
    if next(tower.parameters()).dtype != dtype:
        tower.to(dtype)
        projector.to(dtype)
    if not getattr(tower, "_cofact_casts_pixels", False):  # one hook, however many engines share the model
        tower.register_forward_pre_hook(_cast_pixels)
        tower._cofact_casts_pixels = True  # noqa: SLF001
    return dtype
