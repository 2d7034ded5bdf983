"""Starting the backend the config names: the model in this process behind a DynamicBatcher, or a Ray Serve
deployment of replicas (ray is an optional extra, imported only when asked for)."""

from __future__ import annotations

import asyncio

from cofact_server.serving.backend import StartedBackend
from cofact_server.serving.batcher import DynamicBatcher
from cofact_server.serving.config import ServeConfig
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.worker import build_worker


async def start_local_backend(cfg: ServeConfig, metrics: ServerMetrics) -> StartedBackend:
    """The model in this process: one worker thread behind one DynamicBatcher, warmed before it is ready."""
    worker = await asyncio.get_running_loop().run_in_executor(None, build_worker, cfg)
    batcher = DynamicBatcher(worker, cfg.max_batch, cfg.max_wait_ms / 1e3, cfg.limits.max_queue, metrics)
    await batcher.run_in_worker(worker.warmup)  # on the thread that will run every batch
    worker.count_after_ready(metrics)
    batcher.start()
    return StartedBackend(batcher, worker.spec, worker.metadata(), "in process")


async def start_ray_backend(cfg: ServeConfig, metrics: ServerMetrics) -> StartedBackend:
    from cofact_server.serving.ray_serve import deploy  # ray is an optional extra

    backend, spec, metadata = await asyncio.get_running_loop().run_in_executor(None, deploy, cfg)
    autoscaling = " (autoscaling)" if cfg.ray.autoscale else ""
    return StartedBackend(backend, spec, metadata, f"{cfg.ray.replicas} Ray Serve replica(s){autoscaling}")


async def start_backend(cfg: ServeConfig, metrics: ServerMetrics) -> StartedBackend:
    """The model loaded, warmed and batching, wherever the config puts it."""
    return await (start_ray_backend if cfg.ray.enabled else start_local_backend)(cfg, metrics)
