"""One serving plan, resolved where cofact-serve starts and handed down unchanged: the key map, the CCR settings and
the engine options a server uses are the plan's, wherever they are read."""

import asyncio
import dataclasses
import json
import pickle

import numpy as np
import pytest

from cofact_server.serving.config import CCROverrides, ServeConfig
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.plan import ServingPlan, resolve_plan
from cofact_server.serving.schema import parse_request

KEY_MAP = {"cam/top": "observation.images.image", "observation.images.wrist_image": None, "arm/joints":
           "observation.state"}


def test_a_key_map_flag_reaches_the_schema_the_worker_and_the_metadata_alike():
    from cofact_server.serving.backend_start import start_local_backend

    cfg = ServeConfig(device="cpu", key_map=json.dumps(KEY_MAP), ccr=CCROverrides(top_k=3), max_batch=2)
    plan, verified = resolve_plan(cfg)
    assert dict(plan.key_map) == KEY_MAP and plan.key_map_source == "--key-map"
    assert plan.ccr.top_k == 3 and plan.engine.row_buckets[-1] >= 4  # for max_batch 2, every request guided

    async def start():
        started = await start_local_backend(cfg, plan, ServerMetrics(), verified)
        try:
            return started, started.backend.worker
        finally:
            await started.backend.close()

    started, worker = asyncio.run(start())
    assert started.spec is plan.spec and worker.spec is plan.spec  # the schema the service checks requests with
    assert worker.engine.loaded.policy is verified.policy and worker.engine.ccr is plan.ccr
    meta = started.metadata
    assert (meta.image_keys, meta.image_features, meta.state_key, meta.empty_images) == (
        ("cam/top",), {"cam/top": "observation.images.image"}, "arm/joints", ("observation.images.wrist_image",))
    assert meta.ccr["top_k"] == 3 and meta.checkpoint == str(plan.checkpoint)
    features, _ = parse_request(plan.spec, {"cam/top": np.zeros((32, 32, 3), np.uint8), "arm/joints": [0.0] * plan.spec.state_dim,
                                            "prompt": "reach"}, plan.defaults)
    assert set(features) == {"observation.images.image", "observation.state", "task"}


def test_the_plan_is_frozen_and_crosses_to_a_replica_as_it_is():
    plan, _ = resolve_plan(ServeConfig(device="cpu"))
    with pytest.raises(dataclasses.FrozenInstanceError):
        plan.max_batch = 3
    copy = pickle.loads(pickle.dumps(plan))  # what Ray does to a replica's constructor arguments
    assert copy == plan and isinstance(copy, ServingPlan)


def test_the_config_holds_no_field_for_the_cli_to_fill_in():
    assert "wire_keys" not in {f.name for f in dataclasses.fields(ServeConfig)}
