"""How CofactPI05 runs its hot path: one frozen dataclass, from whose fields the server's flags are made.

Each field's metadata has "help" (and "choices" where the values are few); field names are written as
flags by replacing "_" with "-" (cuda_graphs -> --cuda-graphs).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field, fields

import torch

ATTENTION_KINDS = ("sdpa", "eager")
VISION_DTYPES = ("float32", "bfloat16", "float16")
# Where real-time chunking corrects a guided request's velocity (euler_loop.py): after the guidance (the
# velocity the request integrates) or on v_cond before it.
RTC_ORDERS = ("after-guidance", "before-guidance")
# Requests per batch the row buckets are made for when nothing else says (the server's --max-batch default).
DEFAULT_MAX_REQUESTS = 16


class RowsAboveBuckets(ValueError):
    """A batch with more loop rows than the largest row bucket (it would need a cache, graph and compile of its own)."""


def row_buckets_for(max_requests: int) -> tuple[int, ...]:
    """The row counts the Euler loop pads to for batches of up to `max_requests` requests: powers of two, then the
    rows of that many guided requests (a factual and a counterfactual row each), which is the most a batch can have."""
    top = 2 * max_requests
    buckets = [1]
    while buckets[-1] * 2 < top:
        buckets.append(buckets[-1] * 2)
    return tuple(sorted({*buckets, top}))


DEFAULT_ROW_BUCKETS = row_buckets_for(DEFAULT_MAX_REQUESTS)  # (1, 2, 4, 8, 16, 32)


class EngineOptionError(ValueError):
    """An engine option that cannot be used as given; the one-line message names the flag."""


def row_bucket_list(text: str) -> tuple[int, ...]:
    """--row-buckets: comma-separated positive row counts, e.g. 1,2,4,8,16."""
    try:
        buckets = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated row counts, e.g. 1,2,4,8; got {text!r}") from None
    if not buckets or buckets[0] < 1:
        raise argparse.ArgumentTypeError(f"expected positive row counts, got {text!r}")
    return buckets


MAX_NOISE_SCALE = 4.0


def noise_scale_value(text: str) -> float:
    """--noise-scale: a finite number in [0, MAX_NOISE_SCALE]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= MAX_NOISE_SCALE:  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be in [0, {MAX_NOISE_SCALE:g}], got {text}")
    return value


@dataclass(frozen=True)
class EngineOptions:
    attention: str = field(default="sdpa", metadata={
        "help": "attention kernel of the prefix pass and the action expert: sdpa (grouped-query, no K/V expand) "
                "or eager (lerobot's: K/V expanded to every query head, float32 scores)",
        "choices": ATTENTION_KINDS})
    compile: bool = field(default=False, metadata={
        "help": "torch.compile the action expert's denoise step (CPU and CUDA; the first batch of each row "
                "bucket pays the compilation)"})
    cuda_graphs: bool = field(default=False, metadata={
        "help": "capture the whole Euler loop as one CUDA graph per row bucket and replay it (CUDA only)"})
    vision_dtype: str | None = field(default=None, metadata={
        "help": "dtype of the SigLIP vision tower; unset: the model's dtype on CUDA, float32 (as lerobot) "
                "on the CPU",
        "choices": VISION_DTYPES})
    rtc_order: str = field(default="after-guidance", metadata={
        "help": "where real-time chunking corrects a guided request's velocity: after OPG/CFG (the velocity it "
                "integrates: smooth seams) or on v_cond before them (the guidance may undo part of the pull)",
        "choices": RTC_ORDERS})
    row_buckets: tuple[int, ...] | None = field(default=None, metadata={
        "help": "row counts (factual + counterfactual rows) the Euler loop pads a batch to, so its shapes "
                "repeat (one static cache, CUDA graph and compiled step each); the largest must hold "
                "2 x --max-batch rows (default: powers of two up to that)", "parse": row_bucket_list})
    noise_scale: float = field(default=1.0, metadata={
        "help": "standard deviation of the flow-matching noise every chunk starts from (1: pi0.5's N(0, I); "
                "0: each chunk integrated from zero noise, the same chunk for the same observation; the "
                "temperature of sampling, as the server publishes it)", "parse": noise_scale_value})

    def __post_init__(self) -> None:
        if self.attention not in ATTENTION_KINDS:
            raise EngineOptionError(f"--attention: {self.attention!r} is not one of {', '.join(ATTENTION_KINDS)}")
        if self.rtc_order not in RTC_ORDERS:
            raise EngineOptionError(f"--rtc-order: {self.rtc_order!r} is not one of {', '.join(RTC_ORDERS)}")
        if self.vision_dtype is not None and self.vision_dtype not in VISION_DTYPES:
            raise EngineOptionError(f"--vision-dtype: {self.vision_dtype!r} is not one of {', '.join(VISION_DTYPES)}")
        scale = self.noise_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0.0 <= scale <= MAX_NOISE_SCALE:
            raise EngineOptionError(f"--noise-scale: expected a number in [0, {MAX_NOISE_SCALE:g}], got {scale!r}")
        object.__setattr__(self, "noise_scale", float(scale))
        if self.row_buckets is None:
            return
        buckets = tuple(self.row_buckets)
        if not buckets or any(isinstance(b, bool) or not isinstance(b, int) or b < 1 for b in buckets):
            raise EngineOptionError(f"--row-buckets: expected positive integers, got {self.row_buckets!r}")
        object.__setattr__(self, "row_buckets", tuple(sorted(set(buckets))))

    @property
    def buckets(self) -> tuple[int, ...]:
        """The row buckets as given, else those for batches of DEFAULT_MAX_REQUESTS requests."""
        return self.row_buckets or DEFAULT_ROW_BUCKETS

    def for_max_batch(self, max_batch: int) -> EngineOptions:
        """These options for a server batching up to `max_batch` requests: buckets derived from it when none were
        given; given ones must hold its largest batch (every request guided), so no batch needs one of its own."""
        if self.row_buckets is None:
            return dataclasses.replace(self, row_buckets=row_buckets_for(max_batch))
        if self.row_buckets[-1] < 2 * max_batch:
            raise EngineOptionError(f"--row-buckets: the largest, {self.row_buckets[-1]} rows, is below the "
                                    f"{2 * max_batch} rows of --max-batch {max_batch} guided requests")
        return self

    def formable_buckets(self, max_batch: int) -> tuple[int, ...]:
        """The buckets a batch of up to `max_batch` requests can be padded to (what a warm-up must fill)."""
        top = self.bucket(min(2 * max_batch, self.buckets[-1]))
        return tuple(b for b in self.buckets if b <= top)

    def check_device(self, device: torch.device) -> EngineOptions:
        """These options, if the device can run them (CUDA graphs need CUDA)."""
        if self.cuda_graphs and device.type != "cuda":
            raise EngineOptionError(f"--cuda-graphs needs a CUDA device; this model runs on {device.type}")
        return self

    def vision_torch_dtype(self, device: torch.device, model_dtype: torch.dtype) -> torch.dtype:
        """The vision tower's dtype: as given, else the model's on CUDA and float32 elsewhere (lerobot's choice)."""
        if self.vision_dtype is not None:
            return getattr(torch, self.vision_dtype)
        return model_dtype if device.type == "cuda" else torch.float32

    def bucket(self, rows: int) -> int:
        """The row count a batch of `rows` rows is padded to; RowsAboveBuckets above the largest bucket."""
        padded = next((b for b in self.buckets if b >= rows), None)
        if padded is None:
            raise RowsAboveBuckets(f"a batch of {rows} loop rows is above the largest row bucket ({self.buckets[-1]})")
        return padded

    def describe(self) -> dict:
        return {**{f.name: getattr(self, f.name) for f in fields(self)}, "row_buckets": self.buckets}
