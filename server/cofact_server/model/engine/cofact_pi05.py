"""CofactPI05: lerobot's pi0.5 with a language-masked counterfactual branch, CCR and OPG.

One call serves a batch of B requests, each with its own CofactParams:
  prepare: host work (images, state, prompt tokens and task span, noise, the row plan); it owns its own
          processor instances, so it can run on another thread while the previous batch computes.
  prefix: the vision tower and embeddings run once for the B observations; the prefix rows of
          the requests that need a counterfactual are repeated with their task tokens masked
          out of attention (state tokens kept), and one backbone pass fills the KV cache of all rows.
  CCR:    for requests with beta > 0, the factual rows' K/V at the chosen layers are cleaned of
          the positive eigenspace of Cov(counterfactual) - Cov(factual); counterfactual rows stay.
          Placement "forward" cleans inside the backbone pass (later layers see it), "cache" after it.
  Euler:  the action expert runs on the factual rows plus the counterfactual rows of requests
          with an action-level mode, against a prefix cache written once (expert_step.py); their
          velocities are combined per request (OPG, CFG, ...) in a loop without host syncs (euler_loop.py).
Requests with mode "none" and beta 0 add no rows at all. `reference.py` keeps the path this replaced.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE
from transformers import DynamicCache

from cofact_server.model.engine.counterfactual import (
    CCRRequest,
    backbone_depth,
    default_ccr_settings,
    prefix_with_counterfactual,
)
from cofact_server.model.engine.euler_loop import EulerRunner, RowPlan, bucket_sized_parts, plan_rows
from cofact_server.model.engine.expert_step import ExpertStep
from cofact_server.model.engine.loaded_policy import LoadedPolicy
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.engine.prefix_layout import prompt_buckets
from cofact_server.model.engine.preparation import BatchPreparer, Handoff, ModelInputs
from cofact_server.model.engine.rtc import RTCGuide, RTCPlanner
from cofact_server.model.engine.vision_dtype import set_vision_dtype
from cofact_server.model.method.ccr import CCRSettings
from cofact_server.model.params import CofactParams

log = logging.getLogger(__name__)
DEFAULT_OPTIONS = EngineOptions()


@dataclass
class PreparedBatch(ModelInputs):
    """Model inputs for B requests and, when prepared with their parameters, everything else the model thread needs:
    the requests' noise, their CCR request and the Euler loop's row plan."""

    params: Sequence[CofactParams] | None = None
    noise: torch.Tensor | None = None
    plan: RowPlan | None = None
    ccr_request: CCRRequest | None = None
    cf_index: torch.Tensor | None = None  # plan.cf_of on the device: the rows the counterfactual prefix repeats
    rtc: RTCGuide | None = None  # real-time chunking for the requests that asked for it
    ready: Handoff | None = None  # what the model thread waits on before it reads the batch

    def __len__(self) -> int:
        return self.tokens.shape[0]


@dataclass
class StepTimings:
    """Where the last call spent its time (filled only when profiling, since it synchronises)."""

    seconds: dict[str, float] = field(default_factory=dict)

    def add(self, name: str, dt: float) -> None:
        self.seconds[name] = self.seconds.get(name, 0.0) + dt


class CofactPI05:
    def __init__(self, loaded: LoadedPolicy, options: EngineOptions = DEFAULT_OPTIONS, *,
                 ccr_settings: CCRSettings | None = None, compact_prefix: bool = True):
        self.loaded = loaded
        self.policy = loaded.policy
        self.model = loaded.policy.model
        self.config = loaded.policy.config
        self.device = next(self.policy.parameters()).device
        self.options = options.check_device(self.device)
        self.depth = backbone_depth(self.model)
        # given here, else the checkpoint's own (the loader resolved them), else the paper's footprint for this size
        ccr_settings = ccr_settings or loaded.ccr_settings or default_ccr_settings(self.model)
        self.ccr = ccr_settings.check_depth(self.depth)
        self.action_dim = self.config.output_features[ACTION].shape[0]
        backbone = self.model.paligemma_with_expert.paligemma.model.language_model
        model_dtype = backbone.layers[0].self_attn.q_proj.weight.dtype
        self.vision_dtype = set_vision_dtype(self.model, options.vision_torch_dtype(self.device, model_dtype))
        # compact_prefix=False: lerobot's prefix layout (empty cameras and prompt padding computed, masked)
        self.preparer = BatchPreparer(loaded, self.device, compact=compact_prefix)
        self._preparing = threading.Lock()  # one batch's host work at a time (the preparer's steps keep state)
        self.rtc = RTCPlanner(loaded.postprocessor, self.action_dim, self.config.chunk_size, self.device,
                              max_action_dim=self.config.max_action_dim)
        self.euler = EulerRunner(ExpertStep(self.model, options.attention), self.action_dim, options,
                                 device_lock=self._preparing)
        if options.compile:  # one compile per shape the warm-up makes; past Dynamo's limit it would run eagerly
            allow_compiles_for(len(self.options.buckets) * len(prompt_buckets(self.config.tokenizer_max_length)))
        self.profile = False
        self.timings = StepTimings()
        self._fresh_noise = torch.Generator(device="cpu").manual_seed(int(time.time_ns()) & 0xFFFF_FFFF)

    # ---------------------------------------------------------------- inputs
    @property
    def image_keys(self) -> list[str]:
        return list(self.config.image_features)

    @property
    def state_dim(self) -> int:
        return self.config.input_features[OBS_STATE].shape[0]

    def prepare(self, observations: Sequence[Mapping[str, Any]],
                params: Sequence[CofactParams] | None = None) -> PreparedBatch:
        """Host work for B observations (feature-keyed arrays plus "task") and, given, their parameters.

        Images are [H, W, 3] uint8 or [3, H, W] float in [0, 1]; state is [state_dim]. A camera the
        observations leave out is an empty camera (padded and masked, as lerobot does). Safe to run on
        another thread than the model's (one preparing thread at a time).
        """
        if params is not None and len(params) != len(observations):
            raise ValueError(f"{len(params)} parameter sets for {len(observations)} observations")
        # all of it, device work included, under the lock a CUDA graph capture takes, and on the preparer's stream
        with self._preparing, self.preparer.transfer.preparing() as ready:
            inputs = self.preparer(observations)
            if params is None:
                return PreparedBatch(**vars(inputs), ready=ready)
            to_device = self.preparer.transfer  # every index and mask tensor of the batch made here, not in the pass
            noise = self.noise_for(params)
            plan = plan_rows(params, self.options, self.device, to_device)
            cf_index = to_device(torch.tensor(plan.cf_of, dtype=torch.long)) if plan.cf_of else None
            return PreparedBatch(**vars(inputs), params=list(params), noise=noise, plan=plan,
                                 ccr_request=self._ccr_request(len(params), plan.cf_of, params), cf_index=cf_index,
                                 rtc=self.rtc.plan([p.rtc for p in params]), ready=ready)

    def noise_for(self, params: Sequence[CofactParams]) -> torch.Tensor:
        """Each request's own noise: from its seed when given, so batch-mates cannot change it; scaled by the
        engine's noise_scale (its sampling temperature)."""
        shape = (self.config.chunk_size, self.config.max_action_dim)
        rows = []
        for p in params:
            gen = torch.Generator(device="cpu").manual_seed(p.seed) if p.seed is not None else self._fresh_noise
            rows.append(torch.randn(shape, generator=gen, dtype=torch.float32))
        noise = torch.stack(rows)
        if self.options.noise_scale != 1.0:
            noise = noise * self.options.noise_scale
        return self.preparer.transfer(noise)

    # ---------------------------------------------------------------- the model
    @torch.no_grad()
    def sample_actions(self, batch: PreparedBatch, params: Sequence[CofactParams] | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised, padded action chunks [B, chunk, max_action_dim] for B requests (params: the batch's own when
        it was prepared with them)."""
        prepared = params is None or params is batch.params
        params = batch.params if params is None else params
        if params is None:
            raise ValueError("no parameters: pass them here or to prepare()")
        if len(params) != len(batch):
            raise ValueError(f"{len(params)} parameter sets for {len(batch)} observations")
        self.timings = StepTimings()
        if batch.ready is not None:
            batch.ready.wait(batch)
        cf_index = None
        if prepared and batch.plan is not None:
            plan, ccr_request, rtc, cf_index = batch.plan, batch.ccr_request, batch.rtc, batch.cf_index
            noise = batch.noise if noise is None else noise
        else:
            plan = plan_rows(params, self.options, self.device)
            ccr_request = self._ccr_request(len(params), plan.cf_of, params)
            rtc = self.rtc.plan([p.rtc for p in params])
        noise = self.noise_for(params) if noise is None else noise
        with self._timed("prefix"):  # includes "ccr"
            pad_masks, cache = self._prefix(batch, plan.cf_of, ccr_request, cf_index)
        with self._timed("denoise"):
            return self.euler.run(cache, pad_masks, noise, plan, rtc)

    def _prefix(self, batch: ModelInputs, cf_of: list[int], ccr_request: CCRRequest | None = None,
                cf_index: torch.Tensor | None = None) -> tuple[torch.Tensor, DynamicCache]:
        return prefix_with_counterfactual(self.model, batch.images, batch.image_masks, batch.tokens,
                                          batch.token_masks, batch.task_masks, cf_of, self.options.attention,
                                          ccr_request, cf_index)

    def _ccr_request(self, b: int, cf_of: list[int], params: Sequence[CofactParams]) -> CCRRequest | None:
        """CCR for the requests with beta > 0: row i against its counterfactual row b + cf_of.index(i)."""
        cleaned = [i for i in cf_of if params[i].beta > 0]
        if not cleaned:
            return None
        to_device = self.preparer.transfer
        return CCRRequest(to_device(torch.tensor(cleaned, dtype=torch.long)),
                          to_device(torch.tensor([b + cf_of.index(i) for i in cleaned], dtype=torch.long)),
                          to_device(torch.tensor([params[i].beta for i in cleaned], dtype=torch.float32)),
                          self.ccr, timed=lambda: self._timed("ccr"))

    # ---------------------------------------------------------------- end to end
    def run_prepared(self, prepared: PreparedBatch) -> list[np.ndarray]:
        """Unnormalised action chunks [chunk, action_dim] (float32), one per request of a batch prepared with its
        parameters: the model thread's part of predict."""
        return list(self._actions(prepared))

    def predict(self, observations: Sequence[Mapping[str, Any]], params: Sequence[CofactParams]) -> np.ndarray:
        """Unnormalised action chunks [B, chunk, action_dim] (float32) for B observations; a batch with more loop rows
        than the largest row bucket runs in parts that fit (no bucket is made outside the configured ones)."""
        if len(params) != len(observations):
            raise ValueError(f"{len(params)} parameter sets for {len(observations)} observations")
        parts = bucket_sized_parts(params, self.options.buckets[-1])
        return np.concatenate([self._actions(self.prepare(observations[s], params[s])) for s in parts])

    def _actions(self, prepared: PreparedBatch) -> np.ndarray:
        actions = self.sample_actions(prepared)[:, :, : self.action_dim]
        with self._timed("postprocess"):
            out = self.loaded.postprocessor(actions)
        return out.float().cpu().numpy()

    def _timed(self, name: str):
        return _Timer(self, name)


class _Timer:
    def __init__(self, engine: CofactPI05, name: str):
        self.engine, self.name = engine, name

    def __enter__(self):
        if self.engine.profile:
            _sync(self.engine.device)
            self.start = time.perf_counter()

    def __exit__(self, *exc):
        if self.engine.profile:
            _sync(self.engine.device)
            self.engine.timings.add(self.name, time.perf_counter() - self.start)


def allow_compiles_for(shapes: int) -> None:
    """Raise TorchDynamo's per-function recompile limit (8 by default, after which a function silently runs eagerly)
    to the number of shapes the compiled step will meet, with room for one camera set more."""
    import torch._dynamo.config as dynamo

    dynamo.recompile_limit = max(dynamo.recompile_limit, 2 * shapes)
    dynamo.accumulated_recompile_limit = max(dynamo.accumulated_recompile_limit, 4 * shapes)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
