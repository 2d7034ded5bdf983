"""Building and warming what serves one copy of the model: the worker the plan describes behind a DynamicBatcher,
warmed on the thread that will run every batch. The in-process backend and each Ray replica start so."""

from __future__ import annotations

import asyncio

from cofact_server.model.checkpoints.loading import VerifiedModel
from cofact_server.serving.batcher import DynamicBatcher
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.plan import ServingPlan
from cofact_server.serving.worker import PolicyWorker, build_worker


async def start_warm_batcher(plan: ServingPlan, metrics: ServerMetrics, verified: VerifiedModel | None = None
                             ) -> tuple[PolicyWorker, DynamicBatcher]:
    """The plan's model loaded (off the event loop), warmed up and batching. `verified`: the model the pre-serve
    check built (in the process that ran it)."""
    worker = await asyncio.get_running_loop().run_in_executor(None, build_worker, plan, verified)
    batcher = DynamicBatcher(worker, plan.max_batch, plan.max_wait_s, plan.max_queue, metrics)
    await batcher.run_in_worker(worker.warmup)  # on the thread that will run every batch
    worker.count_after_ready(metrics)
    batcher.start()
    return worker, batcher
