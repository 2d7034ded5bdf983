"""The policy worker: the only code that runs the model. It owns the device; the batcher calls it
from one thread, one batch at a time."""

from __future__ import annotations

import logging
import time
from typing import Any, Sequence

import numpy as np

from cofact_server.model.checkpoint import training_record
from cofact_server.model.cofact_pi05 import CofactPI05
from cofact_server.model.params import CofactParams
from cofact_server.serving.schema import InputSpec

log = logging.getLogger(__name__)


class PolicyWorker:
    def __init__(self, engine: CofactPI05, spec: InputSpec, defaults: CofactParams):
        self.engine = engine
        self.spec = spec
        self.defaults = defaults

    def run_batch(self, observations: Sequence[dict[str, Any]],
                  params: Sequence[CofactParams]) -> list[np.ndarray | Exception]:
        """One result per request: its action chunk, or the exception that request alone caused."""
        try:
            return list(self.engine.predict(observations, params))
        except Exception as exc:  # find the culprit: the others still get their answer
            if len(observations) == 1:
                log.exception("inference failed")
                return [exc]
            log.warning("batch of %d failed (%s); retrying its requests one by one", len(observations), exc)
            return [self.run_batch([o], [p])[0] for o, p in zip(observations, params)]

    def warmup(self) -> float:
        """Run one request of each path (plain, counterfactual with CCR) so the first client pays nothing."""
        from cofact_server.model.demo import synthetic_observation

        log.warning("warming up (one plain and one counterfactual + CCR request) ...")
        t0 = time.perf_counter()
        obs = synthetic_observation(self.engine, "warm up", 0)
        for feature in self.spec.empty_images:  # served empty: warm the path requests will take
            obs.pop(feature, None)
        self.engine.predict([obs, obs], [CofactParams(mode="none", gamma=0.0, beta=0.0, seed=0),
                                         CofactParams(mode="opg", gamma=2.0, beta=0.15, seed=0)])
        return time.perf_counter() - t0

    def metadata(self) -> dict[str, Any]:
        cfg = self.engine.config
        return {
            "server": "cofact-serve",
            "policy_type": cfg.type,
            "checkpoint": str(self.engine.loaded.path),
            "action_dim": self.engine.action_dim,
            "chunk_size": cfg.chunk_size,
            "state_dim": self.spec.state_dim,
            "image_resolution": list(cfg.image_resolution),
            "observation_keys": {**self.spec.wire_keys, "prompt": "task"},
            "empty_images": list(self.spec.empty_images),
            "action_space": getattr(cfg, "action_space", None),
            "defaults": {"mode": self.defaults.mode, "gamma": self.defaults.gamma, "beta": self.defaults.beta},
            "ccr": self.engine.ccr.describe(),  # layers, placement, top_k, eps, eps_mode, solver as applied
            "modes": ["none", "opg", "cfg", "add", "sub"],
            "device": str(self.engine.device),
            "dtype": str(next(self.engine.policy.parameters()).dtype),
            "trained_on": training_record(self.engine.loaded.path),
        }

