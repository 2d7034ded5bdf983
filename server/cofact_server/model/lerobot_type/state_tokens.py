"""An ordinal start for the state's number tokens in a pi0.5 trained from scratch.

pi0.5 writes the normalized state into the prompt as 256 bin numbers ("State: 12 128 255;"). A pi0.5 fine-tuned from
PaliGemma reads them with embeddings that already order the numbers; a small model trained from scratch starts each
bin as an unrelated random vector, so bin 137 says nothing of bin 138 and the policy has to learn every bin of every
dimension apart. `ordinal_code` gives bin k a sinusoidal code of k / 255 instead (neighbouring bins alike, far ones
unlike, as positional encodings order positions), which training then refines.
"""

from __future__ import annotations

import math

import torch

N_BINS = 256  # lerobot's Pi05PrepareStateTokenizerProcessorStep: np.digitize over 256 bins of [-1, 1]
STATE_TOKEN_INITS = ("random", "ordinal")


def ordinal_code(n_bins: int, width: int, norm: float, max_cycles: float = 32.0) -> torch.Tensor:
    """(n_bins, width) rows, each of L2 norm `norm`: sin/cos pairs of k / (n_bins - 1) at width / 2 frequencies
    spaced geometrically from half a cycle to `max_cycles` cycles over the range."""
    if width % 2:
        raise ValueError(f"the ordinal code needs an even width, got {width}")
    x = torch.arange(n_bins, dtype=torch.float64) / (n_bins - 1)
    half = width // 2
    cycles = 0.5 * (2 * max_cycles) ** (torch.arange(half, dtype=torch.float64) / max(1, half - 1))
    angle = 2 * math.pi * x[:, None] * cycles[None, :]
    code = torch.cat([torch.sin(angle), torch.cos(angle)], dim=1)
    return (code / code.norm(dim=1, keepdim=True) * norm).float()


def number_token_ids(tokenizer, n_bins: int = N_BINS) -> list[int]:
    """The token id of each bin's number ("0" ... "255"); ValueError naming the first the tokenizer lacks."""
    ids = []
    for k in range(n_bins):
        i = tokenizer.convert_tokens_to_ids(str(k))
        if i is None or i == tokenizer.unk_token_id:
            raise ValueError(f"the tokenizer has no token for the state bin {k}")
        ids.append(int(i))
    return ids


@torch.no_grad()
def init_state_tokens(embedding: torch.nn.Embedding, ids: list[int]) -> None:
    """Write the ordinal code into the rows `ids` of `embedding`, at the table's mean row norm (so the state's
    tokens start at the scale of every other token). A table on the meta device (a model built to be loaded into)
    holds no values to start from and is left as it is."""
    table = embedding.weight
    if table.is_meta:
        return
    norm = table.norm(dim=1).mean().item()
    table[torch.tensor(ids)] = ordinal_code(len(ids), table.shape[1], norm).to(table.dtype)
