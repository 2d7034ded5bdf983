"""The policy worker: the only code that runs the model. It owns the device; the batcher calls it
from one thread, one batch at a time."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from cofact_client.metadata import AppliedDefaults, ServerMetadata
from cofact_client.vocabulary import PARAMETER_RANGES, PRESETS
from cofact_server.model.checkpoints.loading import VerifiedModel, load_policy, training_record
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.options import DEFAULT_MAX_REQUESTS, EngineOptionError
from cofact_server.model.params import MODE_CODES, CofactParams
from cofact_server.serving.batcher import BatchWorker
from cofact_server.serving.errors import StartupError
from cofact_server.serving.plan import ServingPlan
from cofact_server.serving.schema import COFACT_KEY, PROMPT_KEY, InputSpec

log = logging.getLogger(__name__)


def prompts_per_bucket(engine: CofactPI05, observation: dict[str, Any]) -> dict[int, str]:
    """{prompt length: a task whose batch gets it}: one task per prompt bucket the engine can cut a batch to, found
    by lengthening a task word by word (its tokens depend on the tokenizer and on the state written into it)."""
    budget = engine.config.tokenizer_max_length
    found: dict[int, str] = {}
    words: list[str] = []
    for _ in range(4 * budget):  # a word is at least one token: the budget is reached well before this
        task = " ".join(words)
        found.setdefault(engine.preparer.prompt_length([{**observation, "task": task}]), task)
        if max(found) >= budget:
            break
        words.append(("pick", "the", "red", "cube", "and", "place", "it", "on", "plate")[len(words) % 9])
    return dict(sorted(found.items()))


def warmup_params(rows: int, plain: CofactParams, guided: CofactParams) -> list[CofactParams]:
    """A batch of exactly `rows` loop rows: guided requests (a factual and a counterfactual row each), one plain
    request when `rows` is odd."""
    return [guided] * (rows // 2) + [plain] * (rows % 2)


class PolicyWorker(BatchWorker):
    def __init__(self, engine: CofactPI05, spec: InputSpec, defaults: CofactParams,
                 max_batch: int = DEFAULT_MAX_REQUESTS):
        self.engine = engine
        self.spec = spec
        self.defaults = defaults
        self.max_batch = max_batch  # the batcher's: which row buckets a batch can reach

    def prepare_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> Any:
        """The batch's host work (the batcher runs it on its preparation thread while the model computes the
        previous batch): the prepared batch, or the exception preparing it raised."""
        try:
            return self.engine.prepare(observations, params)
        except Exception as exc:  # noqa: BLE001  (run_prepared isolates the culprit)
            return exc

    def run_prepared(self, prepared: Any, observations: Sequence[dict[str, Any]],
                     params: Sequence[CofactParams]) -> list[np.ndarray | Exception]:
        """One result per request of a batch prepare_batch made: its action chunk, or, when the batch fails, what
        _isolate finds."""
        if isinstance(prepared, Exception):
            return self._isolate(prepared, observations, params)
        try:
            return self.engine.run_prepared(prepared)
        except Exception as exc:  # noqa: BLE001  (isolated: the others still get their answer)
            return self._isolate(exc, observations, params)

    def _isolate(self, failure: Exception, observations: Sequence[dict[str, Any]],
                 params: Sequence[CofactParams]) -> list[np.ndarray | Exception]:
        """After a batch failed with `failure`: a lone request gets that error; a larger batch is run one request at
        a time, so only the requests that fail alone get an error and the others their answer."""
        if len(observations) == 1:
            log.error("inference failed: %s", failure, exc_info=failure)
            return [failure]
        log.warning("batch of %d failed (%s); retrying its requests one by one", len(observations), failure)
        return [self.run_batch([o], [p])[0] for o, p in zip(observations, params)]

    def warmup(self, every_bucket: bool | None = None) -> float:
        """Run plain and counterfactual + CCR requests so the first client pays nothing: a batch for every (row
        bucket, prompt bucket) a batch of up to max_batch requests can reach when something is made per shape (a
        compiled step, a CUDA graph, CUDA's kernel choices; every_bucket None), else one batch. From then on the
        engine counts any shape it meets for the first time (EulerRunner.after_ready). Returns the seconds it took."""
        from cofact_server.model.engine.synthetic import synthetic_observation

        plain = CofactParams(**PRESETS["none"], seed=0)
        guided = CofactParams(**PRESETS["opg+ccr"], seed=0)
        options = self.engine.options
        if every_bucket is None:
            every_bucket = options.compile or options.cuda_graphs or self.engine.device.type == "cuda"
        buckets = options.formable_buckets(self.max_batch)
        # rows that pad to each bucket (a bucket above the largest batch gets that batch, as serving would give it)
        rows = [min(b, 2 * self.max_batch) for b in buckets] if every_bucket else [min(3, buckets[-1])]
        obs = synthetic_observation(self.engine, "warm up", 0)
        for feature in self.spec.empty_images:  # served empty: warm the path requests will take
            obs.pop(feature, None)
        prompts = prompts_per_bucket(self.engine, obs) if every_bucket else {0: "warm up"}
        shapes = [(n, task) for task in prompts.values() for n in rows]
        log.info("warming up: %d batch(es), plain and counterfactual + CCR requests, %s ...", len(shapes),
                 f"row buckets {', '.join(map(str, buckets))} x prompt buckets {', '.join(map(str, prompts))}"
                 if every_bucket else "one batch (eager on the CPU: nothing is made per shape)")
        t0 = time.perf_counter()
        for i, (n, task) in enumerate(shapes, 1):
            t, params = time.perf_counter(), warmup_params(n, plain, guided)
            self.engine.predict([{**obs, "task": task}] * len(params), params)
            log.info("warm-up %d/%d: %d rows (%d requests) in %.1f s", i, len(shapes), n, len(params),
                      time.perf_counter() - t)
        seconds = time.perf_counter() - t0
        self.engine.euler.serving = True
        log.info("warmed up in %.1f s: %d shapes (row bucket x prefix length) ready", seconds,
                 len(self.engine.euler.shapes))
        return seconds

    def count_after_ready(self, metrics) -> None:
        """Shapes the engine meets for the first time after the warm-up, and what they compile or capture while
        serving, counted in the server's metrics (cofact_after_ready_total{kind})."""
        self.engine.euler.on_after_ready = lambda kind: metrics.after_ready.labels(kind).inc()

    def metadata(self) -> ServerMetadata:
        cfg = self.engine.config
        return ServerMetadata(
            policy_type=cfg.type,
            checkpoint=str(self.engine.loaded.path),
            image_keys=tuple(self.spec.image_keys),
            state_key=self.spec.state_key[0],
            prompt_key=PROMPT_KEY,
            cofact_key=COFACT_KEY,
            action_dim=self.engine.action_dim,
            chunk_size=cfg.chunk_size,
            state_dim=self.spec.state_dim,
            image_resolution=tuple(cfg.image_resolution),
            defaults=AppliedDefaults(self.defaults.mode, self.defaults.gamma, self.defaults.beta),
            modes=tuple(MODE_CODES),
            image_features=dict(self.spec.image_keys),
            empty_images=tuple(self.spec.empty_images),
            action_space=getattr(cfg, "action_space", None),
            ccr=self.engine.ccr.describe(),  # layers, placement, top_k, eps, eps_mode, solver as applied
            device=str(self.engine.device),
            dtype=str(next(self.engine.policy.parameters()).dtype),
            trained_on=training_record(self.engine.loaded.path),
            parameter_ranges=PARAMETER_RANGES,
            noise_scale=self.engine.options.noise_scale,
        )


def build_worker(plan: ServingPlan, verified: VerifiedModel | None = None) -> PolicyWorker:
    """Load the plan's checkpoint (torch threads, device, dtype, tokenizer, statistics) and put the engine it
    describes on it. `verified`: the model the pre-serve check built, filled instead of building another."""
    import torch

    if plan.threads:
        torch.set_num_threads(plan.threads)
    loaded = load_policy(plan.checkpoint, device=plan.device, dtype=plan.dtype, tokenizer=plan.tokenizer,
                         stats=plan.stats, verified=verified)
    try:
        engine = CofactPI05(loaded, plan.engine, ccr_settings=plan.ccr)
    except EngineOptionError as exc:
        raise StartupError(str(exc)) from exc
    return PolicyWorker(engine, plan.spec, plan.defaults, plan.max_batch)
