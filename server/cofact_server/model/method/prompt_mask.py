"""Which prompt tokens are the task: the span the counterfactual branch masks out.

pi0.5 writes each prompt as "Task: {task}, State: {digits};\nAction: " (lerobot's
Pi05PrepareStateTokenizerProcessorStep). The counterfactual keeps everything but {task}, so the
state digits and the prompt scaffold still condition it.

The rule: a token is masked when it carries at least one character of {task}. Subword tokenizers
make tokens that straddle the span's edges: Gemma's SentencePiece pieces include the space before
a word ("▁pick" covers " pick", one scaffold character and four task characters), and punctuation
merges across the task's end ("drawer." + ", State" gives a token ".,"). Such a token is masked, so
the counterfactual never sees a task character; the price is at most one scaffold character at each
end of the span. A token of scaffold or state characters only is never masked.
"""

from __future__ import annotations

import torch

TASK_PREFIX = "Task: "
STATE_MARKER = ", State: "


class PromptFormatError(ValueError):
    """A prompt that does not follow pi0.5's "Task: ..., State: ...;" format."""


def task_char_span(prompt: str) -> tuple[int, int]:
    if not prompt.startswith(TASK_PREFIX):
        raise PromptFormatError(f"prompt does not start with {TASK_PREFIX!r}: {prompt[:40]!r}")
    end = prompt.rfind(STATE_MARKER)
    if end < 0:
        raise PromptFormatError(f"prompt has no {STATE_MARKER!r} marker: {prompt[:60]!r}")
    return len(TASK_PREFIX), end


def task_token_mask(tokenizer, prompts: list[str], max_length: int,
                    expected_ids: torch.Tensor | None = None) -> torch.Tensor:
    """[B, max_length] bool: True where a token carries at least one character of the prompt's task span.

    Tokenises exactly as lerobot's TokenizerProcessorStep does (right padding to max_length,
    truncation) and, given the ids that step produced, checks that they agree.
    """
    enc = tokenizer(prompts, max_length=max_length, truncation=True, padding="max_length",
                    padding_side="right", return_offsets_mapping=True, return_tensors="pt")
    if expected_ids is not None and not torch.equal(enc["input_ids"], expected_ids.cpu()):
        raise PromptFormatError("task-span tokenisation disagrees with the preprocessor's tokens")
    return task_mask_from_offsets(prompts, enc["offset_mapping"], enc["attention_mask"])


def task_mask_from_offsets(prompts: list[str], offsets: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """The task-span mask from a tokenisation's offset mapping [B, L, 2] ((0, 0) for special/pad tokens) and its
    attention mask [B, L], so a caller that tokenises with offsets once needs no second pass."""
    spans = torch.tensor([task_char_span(p) for p in prompts])
    start, end = offsets[..., 0], offsets[..., 1]
    overlaps = (start < spans[:, None, 1]) & (end > spans[:, None, 0]) & (end > start)
    return overlaps & attention_mask.bool()
