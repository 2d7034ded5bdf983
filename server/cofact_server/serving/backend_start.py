"""Starting the backend the config names: the model in this process behind a DynamicBatcher, or a Ray Serve
deployment of replicas (ray is an optional extra, imported only when asked for)."""

from __future__ import annotations

import asyncio

from cofact_server.model.checkpoints.loading import VerifiedModel
from cofact_server.serving.backend import StartedBackend
from cofact_server.serving.config import ServeConfig
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.plan import ServingPlan
from cofact_server.serving.warm_start import start_warm_batcher


async def start_local_backend(cfg: ServeConfig, plan: ServingPlan, metrics: ServerMetrics,
                              verified: VerifiedModel | None = None) -> StartedBackend:
    """The model in this process: one worker thread behind one DynamicBatcher, warmed before it is ready."""
    worker, batcher = await start_warm_batcher(plan, metrics, verified)
    return StartedBackend(batcher, plan.spec, worker.metadata(), "in process")


async def start_ray_backend(cfg: ServeConfig, plan: ServingPlan, metrics: ServerMetrics,
                            verified: VerifiedModel | None = None) -> StartedBackend:
    """Replicas in their own processes, each loading the plan's checkpoint (`verified` stays here)."""
    from cofact_server.serving.ray_serve import deploy  # ray is an optional extra

    backend, metadata = await asyncio.get_running_loop().run_in_executor(None, deploy, cfg, plan)
    autoscaling = " (autoscaling)" if cfg.ray.autoscale else ""
    return StartedBackend(backend, plan.spec, metadata, f"{cfg.ray.replicas} Ray Serve replica(s){autoscaling}")


async def start_backend(cfg: ServeConfig, plan: ServingPlan, metrics: ServerMetrics,
                        verified: VerifiedModel | None = None) -> StartedBackend:
    """The plan's model loaded, warmed and batching, wherever the config puts it."""
    start = start_ray_backend if cfg.ray.enabled else start_local_backend
    return await start(cfg, plan, metrics, verified)
