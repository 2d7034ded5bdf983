"""An observation with a checkpoint's own features and random content (the server's warm-up, the demo)."""

from __future__ import annotations

import numpy as np

from cofact_server.model.engine.cofact_pi05 import CofactPI05


def synthetic_observation(engine: CofactPI05, task: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    obs = {key: rng.integers(0, 256, (*engine.config.image_features[key].shape[1:], 3), dtype=np.uint8)
           for key in engine.image_keys}
    obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
    obs["task"] = task
    return obs
