import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import numpy as np
import pytest


def pytest_configure(config):
    try:
        import torch
    except ImportError:  # the client-only environment has no torch
        return
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_engine():
    from cofact_server.checkpoint import load_policy
    from cofact_server.model import CofactPI05

    return CofactPI05(load_policy(device="cpu", dtype="float32"))


TASKS = ["put the red cube on the plate", "pick the blue ball", "open the top drawer",
         "move the tennis ball from the yellow plate to the blue plate"]


def random_observations(engine, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        obs = {key: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for key in engine.image_keys}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = TASKS[i % len(TASKS)]
        out.append(obs)
    return out


@pytest.fixture
def observations(tiny_engine):
    return random_observations(tiny_engine, 8)


@pytest.fixture(scope="session")
def make_observations():
    return random_observations
