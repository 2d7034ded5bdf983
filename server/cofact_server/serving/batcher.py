"""DynamicBatcher: one queue for every connection and transport, one model worker.

A batch closes when it holds max_batch requests or when its oldest request has waited
max_wait (Triton's max_queue_delay); while the model computes, the next batch keeps filling
until the model is free or the batch is full. The model runs in a single worker thread, so the
event loop keeps serving connections while a batch computes. A worker that is a StagedBatchWorker
(PolicyWorker) has its batches' host work run on a preparation thread of its own, overlapping the
previous batch's compute.
"""

from __future__ import annotations

import asyncio
import logging
import time
from abc import abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from cofact_server.model.params import CofactParams
from cofact_server.serving.backend import InferResult
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.schema import RequestError

log = logging.getLogger(__name__)
RunBatch = Callable[[Sequence[dict[str, Any]], Sequence[CofactParams]], list]


@runtime_checkable
class BatchWorker(Protocol):
    """What the batcher runs batches on, one at a time from its model thread."""

    def run_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> list:
        """One result per request: its action chunk, or the exception that request alone caused."""


class StagedBatchWorker(BatchWorker):
    """A worker whose batches run in two stages, declared by subclassing this (not by having the methods): the host
    work (prepare_batch, on the batcher's preparation thread while the previous batch computes) and the model's
    (run_prepared, on its thread)."""

    @abstractmethod
    def prepare_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> Any:
        """The prepared batch, or the exception preparing it raised."""

    @abstractmethod
    def run_prepared(self, prepared: Any, observations: Sequence[dict[str, Any]],
                     params: Sequence[CofactParams]) -> list:
        """run_batch for a batch prepare_batch made."""


@dataclass
class _CallableWorker:
    run_batch: RunBatch


@dataclass
class _Pending:
    observation: dict[str, Any]
    params: CofactParams
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


class DynamicBatcher:
    """The in-process Backend (backend.py)."""

    def __init__(self, worker: BatchWorker | RunBatch, max_batch: int = 16, max_wait_s: float = 0.005,
                 max_queue: int = 256, metrics: ServerMetrics | None = None):
        if max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        self.worker = worker if isinstance(worker, BatchWorker) else _CallableWorker(worker)
        self.run_batch = self.worker.run_batch
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.metrics = metrics or ServerMetrics()
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-worker")
        self._staged = worker if isinstance(worker, StagedBatchWorker) else None
        self._prepare_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch-preparation")
        self._held = 0  # requests of the batch prepared ahead, out of the queue but not yet computing
        self._task: asyncio.Task | None = None
        self._accepting = True
        self._inflight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        self.metrics.queued.set_function(lambda: self.queued)  # read at each scrape: it follows the queue

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="dynamic-batcher")

    @property
    def queued(self) -> int:
        return self._queue.qsize() + self._held

    @property
    def inflight(self) -> int:
        return self._inflight

    async def run_in_worker(self, fn: Callable[[], Any]) -> Any:
        """Run fn on the model worker thread (for warm-up)."""
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn)

    async def submit(self, features: dict[str, Any], params: CofactParams,
                     timeout_s: float | None = None, session: str | None = None) -> InferResult:
        """Queue one request and wait for its own result.

        Raises RequestError with code RESOURCE_EXHAUSTED (queue full), UNAVAILABLE (shutting
        down) or DEADLINE_EXCEEDED (no result within timeout_s; the request is dropped unrun if
        it had not reached the model yet). `session` matters only to multi-replica backends.
        """
        if not self._accepting:
            raise RequestError("the server is shutting down", code="UNAVAILABLE")
        if self.queued >= self.max_queue:
            raise RequestError(f"overloaded: {self.queued} requests already queued", code="RESOURCE_EXHAUSTED")
        pending = _Pending(features, params, asyncio.get_running_loop().create_future())
        self._inflight += 1
        self._idle.clear()
        self.metrics.inflight.set(self._inflight)
        self._queue.put_nowait(pending)
        try:
            return await asyncio.wait_for(pending.future, timeout_s)
        except TimeoutError:
            raise RequestError(f"no result within the request timeout of {timeout_s:.3g} s",
                               code="DEADLINE_EXCEEDED") from None
        finally:
            self._inflight -= 1
            self.metrics.inflight.set(self._inflight)
            if self._inflight == 0:
                self._idle.set()

    async def _next_batch(self, computing: asyncio.Task | None = None) -> list[_Pending]:
        batch = [await self._queue.get()]
        deadline = batch[0].enqueued + self.max_wait_s
        while len(batch) < self.max_batch:
            try:
                batch.append(self._queue.get_nowait())
                continue
            except asyncio.QueueEmpty:
                pass
            if computing is not None and not computing.done():  # the model is busy: keep filling meanwhile
                getter = asyncio.ensure_future(self._queue.get())
                await asyncio.wait({getter, computing}, return_when=asyncio.FIRST_COMPLETED)
                if getter.done() or not getter.cancel():
                    batch.append(getter.result())
                if computing.done():  # the finished batch's clients get max_wait to come back and join this one
                    deadline = max(deadline, time.perf_counter() + self.max_wait_s)
                continue
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except TimeoutError:
                break
        return batch

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        computing: asyncio.Task | None = None
        try:
            while True:
                if self._staged is None and computing is not None:  # nothing to do ahead: let the batch fill
                    await computing
                batch = await self._next_batch(computing)
                self._held = len(batch)
                live = [p for p in batch if not p.future.done()]  # timed-out or abandoned requests are skipped
                if not live:
                    self._held = 0
                    continue
                observations, params = [p.observation for p in live], [p.params for p in live]
                prepared = None
                if self._staged is not None:  # host work while the previous batch still computes
                    prepared = await loop.run_in_executor(self._prepare_executor, self._staged.prepare_batch,
                                                          observations, params)
                if computing is not None:
                    await computing
                self._held = 0
                computing = loop.create_task(self._compute(live, observations, params, prepared))
        finally:
            if computing is not None and not computing.done():
                computing.cancel()

    async def _compute(self, live: list[_Pending], observations: list, params: list, prepared: Any) -> None:
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        try:
            if self._staged is not None:
                results = await loop.run_in_executor(self._executor, self._staged.run_prepared, prepared,
                                                     observations, params)
            else:
                results = await loop.run_in_executor(self._executor, self.run_batch, observations, params)
        except Exception as exc:  # noqa: BLE001  (the worker isolates per-request failures; this is a worker bug)
            log.exception("the batch worker failed")
            results = [exc] * len(live)
        compute = time.perf_counter() - start
        self.metrics.compute_duration.observe(compute)
        self.metrics.batch_size.observe(len(live))
        for p, result in zip(live, results):
            self.metrics.queue_duration.observe(start - p.enqueued)
            if p.future.done():
                continue
            if isinstance(result, BaseException):
                # the exception's text is the server's business (logged by the worker), not the client's
                p.future.set_exception(RequestError("inference failed (logged by the server)", code="INTERNAL"))
            else:
                p.future.set_result(InferResult(result, start - p.enqueued, compute, len(live)))

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Stop accepting, then wait until everything accepted has been answered."""
        self._accepting = False
        try:
            await asyncio.wait_for(self._idle.wait(), timeout_s)
        except TimeoutError:
            pass

    async def readiness(self) -> dict[str, Any]:
        return {"queued": self.queued}  # one process, no replicas

    async def replica_metrics(self) -> dict[str, bytes]:
        return {}

    def end_session(self, session: str) -> None:
        """Sessions need no bookkeeping when one batcher serves them all."""

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self._executor.shutdown(wait=True)
        self._prepare_executor.shutdown(wait=True)
