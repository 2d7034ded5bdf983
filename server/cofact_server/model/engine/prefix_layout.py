"""The compact prefix layout: only the tokens that count go through the backbone.

lerobot's prefix is every camera's image tokens (an empty camera as an image of -1 whose tokens are masked) and the
prompt padded to `tokenizer_max_length` (padding masked). A masked token is no key of any real token, and the
positions lerobot gives real tokens are the cumulative sum of the pad mask, so leaving masked tokens out changes
no real token's result, the counterfactual's task mask, CCR's token sets or the action expert's attention:
  - a camera masked in every row of the batch (an empty camera) contributes no tokens and skips the vision tower;
  - the prompt (right-padded) is cut to the longest prompt of the batch, rounded up to a prompt bucket (powers of
    two from PROMPT_BUCKET, the tokenizer's budget last), so prefix shapes repeat batch after batch.
A camera masked in some rows only stays (its tokens are real in the other rows).
"""

from __future__ import annotations

import torch

# The smallest prompt bucket; the others double up to the tokenizer's budget: 16, 32, 64, 128, 200 at pi0.5's 200.
# Few enough shapes that the warm-up can compile or capture every (row bucket, prompt bucket) before serving (5 x 6
# at --max-batch 16, where multiples of 16 made 13 x 6); the padding is under 2x the prompt, beside 256 image tokens
# a camera.
PROMPT_BUCKET = 16


def prompt_length_bucket(longest: int, max_length: int, step: int = PROMPT_BUCKET) -> int:
    """The prompt length a batch whose longest prompt has `longest` tokens is cut to: the smallest of `step`,
    2 x step, 4 x step, ... that holds it, capped at the tokenizer's `max_length`."""
    bucket = step
    while bucket < longest:
        bucket *= 2
    return min(max_length, bucket)


def prompt_buckets(max_length: int, step: int = PROMPT_BUCKET) -> tuple[int, ...]:
    """Every prompt length a batch can be cut to (what a warm-up must cover)."""
    buckets = [min(max_length, step)]
    while buckets[-1] < max_length:
        buckets.append(min(max_length, buckets[-1] * 2))
    return tuple(buckets)


def trim_prompts(max_length: int, token_masks: torch.Tensor, *per_token: torch.Tensor) -> list[torch.Tensor]:
    """token_masks and every other [B, L] tensor of a right-padded prompt batch, cut to the batch's bucket length.

    Reads the masks' lengths (a host sync on a device tensor: call it on the host side of a batch)."""
    longest = int(token_masks.sum(dim=1).max()) if token_masks.numel() else 0
    keep = prompt_length_bucket(longest, max_length)
    if keep >= token_masks.shape[1]:
        return [token_masks, *per_token]
    if token_masks[:, keep:].any():
        raise ValueError("prompt tokens are not right-padded: a real token lies past the longest prompt's length")
    return [t[:, :keep].contiguous() for t in (token_masks, *per_token)]


def present_cameras(images: list[torch.Tensor], image_masks: list[torch.Tensor]
                    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The cameras that are real in at least one row of the batch (a host sync per camera on a device tensor)."""
    kept = [(img, mask) for img, mask in zip(images, image_masks, strict=True) if bool(mask.any())]
    return [img for img, _ in kept], [mask for _, mask in kept]


def compact_prefix_inputs(images: list[torch.Tensor], image_masks: list[torch.Tensor], tokens: torch.Tensor,
                          token_masks: torch.Tensor, *per_token: torch.Tensor, max_length: int | None = None
                          ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor, torch.Tensor,
                                     list[torch.Tensor]]:
    """lerobot-layout prefix inputs (every camera, prompts padded to the budget) in the compact layout:
    (images, image_masks, tokens, token_masks, [the other per-token tensors, cut alike])."""
    images, image_masks = present_cameras(images, image_masks)
    masks, tokens, *rest = trim_prompts(max_length or tokens.shape[1], token_masks, tokens, *per_token)
    return images, image_masks, tokens, masks, rest
