"""Host work for a batch, ready to run off the model thread: images stacked per camera (uint8 until the
conversion to the model's pixels; resized in batches only when their size is not the model's), the
state normalised and written into the prompt by lerobot's own steps, and the prompt tokenised once,
with the offsets that give the task span. By default the inputs are in the compact prefix layout
(prefix_layout.py): no empty cameras, prompts cut to the batch's bucket length.

lerobot's processor steps keep per-call state (`self.transition`), so a BatchPreparer owns copies
of the checkpoint's preprocessing steps: one preparer per thread.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.policies.common.vla_utils import resize_with_pad_torch
from lerobot.processor import DeviceProcessorStep, TokenizerProcessorStep
from lerobot.utils.constants import OBS_STATE

from cofact_server.model.engine.prefix_layout import trim_prompts
from cofact_server.model.method.prompt_mask import task_mask_from_offsets


@dataclass
class ModelInputs:
    """Model inputs for B requests: pixels in [-1, 1] per camera, empty cameras masked, prompt tokens."""

    images: list[torch.Tensor]
    image_masks: list[torch.Tensor]
    tokens: torch.Tensor
    token_masks: torch.Tensor
    task_masks: torch.Tensor  # [B, L] True on the task span of each prompt


@dataclass
class Handoff:
    """How the model thread takes a batch prepared on another stream: it waits for the preparation's event, and has
    each of the batch's tensors remember its stream (so the allocator cannot hand their memory to the next batch's
    copies while the model still reads them). Nothing to do off CUDA."""

    event: Any = None  # torch.cuda.Event recorded after the preparation's last device work

    def wait(self, batch: Any) -> None:
        if self.event is None:
            return
        stream = torch.cuda.current_stream()
        stream.wait_event(self.event)
        for t in tensors_of(batch):
            if t.is_cuda:
                t.record_stream(stream)


def tensors_of(value: Any) -> Iterator[torch.Tensor]:
    """Every tensor held by a batch: in dataclass fields, lists, tuples and dicts, at any depth."""
    if isinstance(value, torch.Tensor):
        yield value
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield from tensors_of(getattr(value, f.name))
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from tensors_of(item)
    elif isinstance(value, dict):
        for item in value.values():
            yield from tensors_of(item)


class DeviceTransfer:
    """The preparation's host -> device copies. On CUDA they come from pinned memory, on a stream of their own:
    a pageable copy on the default stream would wait for the model's work queued there, so preparation would not
    overlap compute. The model thread waits on the Handoff's event, never on the whole stream."""

    def __init__(self, device: torch.device):
        self.device = device
        self.stream = torch.cuda.Stream(device) if device.type == "cuda" else None

    def __call__(self, host: torch.Tensor) -> torch.Tensor:
        if self.stream is None:
            return host.to(self.device)
        return host.pin_memory().to(self.device, non_blocking=True)

    @contextmanager
    def preparing(self) -> Iterator[Handoff]:
        """Run the block's device work on the copy stream; the Handoff gets its event when the block ends."""
        handoff = Handoff()
        if self.stream is None:
            yield handoff
            return
        with torch.cuda.stream(self.stream):
            yield handoff
            handoff.event = torch.cuda.Event()
            handoff.event.record(self.stream)


class BatchPreparer:
    """`compact` (the default): the compact prefix layout; False: lerobot's (every camera, prompts padded to
    tokenizer_max_length), the layout the compact one is checked against."""

    def __init__(self, loaded, device: torch.device, compact: bool = True):
        steps = copy.deepcopy(loaded.preprocessor)  # per-call state: this preparer's own instances
        at = next((i for i, s in enumerate(steps.steps) if isinstance(s, TokenizerProcessorStep)), None)
        if at is None:
            raise ValueError(f"{loaded.path}: the preprocessor has no tokenizer step")
        after = [type(s).__name__ for s in steps.steps[at + 1:] if not isinstance(s, DeviceProcessorStep)]
        if after:
            raise ValueError(f"{loaded.path}: preprocessor steps after the tokenizer are not supported: {after}")
        self.state_and_prompt = steps[:at]  # rename, batch, normalise, pi0.5's prompt with the state digits
        self.tokenizer_step: TokenizerProcessorStep = steps.steps[at]
        self.config = loaded.policy.config
        self.device = device
        self.transfer = DeviceTransfer(device)
        self.compact = compact

    @property
    def image_keys(self) -> list[str]:
        return list(self.config.image_features)

    def __call__(self, observations: Sequence[Mapping[str, Any]]) -> ModelInputs:
        images, image_masks = self.camera_pixels(observations)
        state = torch.from_numpy(np.stack([np.asarray(o[OBS_STATE], dtype=np.float32) for o in observations]))
        processed = self.state_and_prompt({OBS_STATE: state, "task": [str(o["task"]) for o in observations]})
        tokens, token_masks, task_masks = self.tokenize(processed["task"])
        to_device = self.transfer
        return ModelInputs(images, image_masks, to_device(tokens), to_device(token_masks), to_device(task_masks))

    def prompt_length(self, observations: Sequence[Mapping[str, Any]]) -> int:
        """The prompt length (tokens, after the cut to a prompt bucket) a batch of these observations gets; only
        their state and task are read."""
        state = torch.from_numpy(np.stack([np.asarray(o[OBS_STATE], dtype=np.float32) for o in observations]))
        processed = self.state_and_prompt({OBS_STATE: state, "task": [str(o["task"]) for o in observations]})
        return self.tokenize(processed["task"])[0].shape[1]

    def tokenize(self, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(ids, attention mask, task mask) [B, L] in one tokeniser pass, with the tokenizer step's settings."""
        step = self.tokenizer_step
        enc = step.input_tokenizer(prompts, max_length=step.max_length, truncation=step.truncation,
                                   padding=step.padding, padding_side=step.padding_side,
                                   return_offsets_mapping=True, return_tensors="pt")
        ids, masks = enc["input_ids"], enc["attention_mask"].to(torch.bool)
        task_masks = task_mask_from_offsets(prompts, enc["offset_mapping"], masks)
        if self.compact and step.padding_side == "right":  # on the host, before any device copy: no sync
            masks, ids, task_masks = trim_prompts(step.max_length, masks, ids, task_masks)
        return ids, masks, task_masks

    def camera_pixels(self, observations: Sequence[Mapping[str, Any]]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per camera [B, 3, H, W] in [-1, 1] and its mask [B]; as lerobot's _preprocess_images, a camera the
        observations leave out is an image of -1 with mask False, after the cameras that are present (in the
        compact layout it is left out: no pixels, no tokens)."""
        b, resolution = len(observations), tuple(self.config.image_resolution)
        images, masks, missing = [], [], 0
        for key in self.image_keys:
            fed = [key in o for o in observations]
            if any(fed) and not all(fed):
                raise ValueError(f"{key}: present in some observations of the batch and not in others")
            if not all(fed):
                missing += 1
                continue
            images.append(model_pixels([o[key] for o in observations], resolution, self.device, self.transfer))
            masks.append(torch.ones(b, dtype=torch.bool, device=self.device))
        if not images:
            raise ValueError(f"every camera is missing from the batch; expected at least one of {self.image_keys}")
        for _ in range(0 if self.compact else missing):
            images.append(torch.full_like(images[0], -1.0))
            masks.append(torch.zeros(b, dtype=torch.bool, device=self.device))
        return images, masks


def model_pixels(images: Sequence[Any], resolution: tuple[int, int], device: torch.device,
                 to_device: DeviceTransfer | None = None) -> torch.Tensor:
    """[B, 3, H, W] float32 in [-1, 1] from one camera's images: uint8 [H, W, 3] / [3, H, W] or float [0, 1].

    Images are stacked on the host as they come (uint8 stays uint8: a quarter of float32's bytes) in one group per
    source size and layout, copied to the device, and converted there; a size other than the model's is resized
    there too, with lerobot's resize_with_pad_torch in float (what the reference path did per image on the host).
    """
    to_device = to_device or DeviceTransfer(device)
    arrays = [np.asarray(img) for img in images]
    hw_last = [a.ndim == 3 and a.shape[-1] == 3 and a.shape[0] != 3 for a in arrays]
    groups: dict[tuple, list[int]] = {}
    for i, (a, last) in enumerate(zip(arrays, hw_last)):
        groups.setdefault((a.shape, a.dtype == np.uint8, last), []).append(i)
    out: list[torch.Tensor | None] = [None] * len(arrays)
    for (_, is_u8, last), idx in groups.items():
        host = torch.from_numpy(np.stack([arrays[i] if is_u8 else arrays[i].astype(np.float32, copy=False)
                                          for i in idx]))
        group = to_device(host)
        group = group.permute(0, 3, 1, 2) if last else group  # [n, 3, h, w]
        group = group.float() / 255.0 if is_u8 else group.float()
        if tuple(group.shape[-2:]) != tuple(resolution):
            group = resize_with_pad_torch(group.contiguous(), *resolution)
        if len(groups) == 1:
            return group.contiguous() * 2.0 - 1.0
        for i, img in zip(idx, group):
            out[i] = img
    return torch.stack(out) * 2.0 - 1.0
