"""DynamicBatcher: one queue for every connection and transport, one model worker.

A batch closes when it holds max_batch requests or when its oldest request has waited
max_wait (Triton's max_queue_delay); while the model computes, the next batch keeps filling
until the model is free or the batch is full. The model runs in a single worker thread, so the
event loop keeps serving connections while a batch computes. Every worker runs a batch in two stages:
its host work on a preparation thread of its own, overlapping the previous batch's compute, then the
model's on the model thread (a FunctionWorker prepares nothing).
"""

from __future__ import annotations

import asyncio
import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from cofact_server.model.params import CofactParams
from cofact_server.serving.backend import InferResult
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.schema import RequestError

log = logging.getLogger(__name__)
INTERNAL_FAILURE = "inference failed (logged by the server)"  # what a client hears; the reason is logged here
RunBatch = Callable[[Sequence[dict[str, Any]], Sequence[CofactParams]], list]


class BatchWorker(ABC):
    """What the batcher runs batches on, in two stages: the host work (prepare_batch, on the batcher's preparation
    thread while the previous batch computes) and the model's (run_prepared, on its model thread)."""

    @abstractmethod
    def prepare_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> Any:
        """The prepared batch, or the exception preparing it raised."""

    @abstractmethod
    def run_prepared(self, prepared: Any, observations: Sequence[dict[str, Any]],
                     params: Sequence[CofactParams]) -> list:
        """One result per request of a batch prepare_batch made: its action chunk, or the exception that request
        alone caused."""

    def run_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> list:
        """Both stages in turn on the calling thread (a batch outside the batcher)."""
        return self.run_prepared(self.prepare_batch(observations, params), observations, params)


class FunctionWorker(BatchWorker):
    """A function (observations, params) -> results as a worker with nothing to prepare: all of it runs on the
    model thread."""

    def __init__(self, run: RunBatch):
        self.run = run

    def prepare_batch(self, observations: Sequence[dict[str, Any]], params: Sequence[CofactParams]) -> None:
        return None

    def run_prepared(self, prepared: None, observations: Sequence[dict[str, Any]],
                     params: Sequence[CofactParams]) -> list:
        return self.run(observations, params)


@dataclass
class _Pending:
    observation: dict[str, Any]
    params: CofactParams
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


class DynamicBatcher:
    """The in-process Backend (backend.py)."""

    def __init__(self, worker: BatchWorker, max_batch: int = 16, max_wait_s: float = 0.005,
                 max_queue: int = 256, metrics: ServerMetrics | None = None):
        if max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        if not isinstance(worker, BatchWorker):
            raise TypeError(f"the worker must be a BatchWorker (a function: FunctionWorker(it)), "
                            f"got {type(worker).__name__}")
        self.worker = worker
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.metrics = metrics or ServerMetrics()
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-worker")
        self._prepare_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch-preparation")
        self._held = 0  # requests of the next batch (filling or prepared), out of the queue but not yet computing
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
        batch: list[_Pending] = []

        def take(pending: _Pending) -> None:
            batch.append(pending)
            self._held += 1  # out of the queue, still waiting: counted as queued

        take(await self._queue.get())
        deadline = batch[0].enqueued + self.max_wait_s
        while len(batch) < self.max_batch:
            try:
                take(self._queue.get_nowait())
                continue
            except asyncio.QueueEmpty:
                pass
            if computing is not None and not computing.done():  # the model is busy: keep filling meanwhile
                getter = asyncio.ensure_future(self._queue.get())
                await asyncio.wait({getter, computing}, return_when=asyncio.FIRST_COMPLETED)
                if getter.done() or not getter.cancel():
                    take(getter.result())
                if computing.done():  # the finished batch's clients get max_wait to come back and join this one
                    deadline = max(deadline, time.perf_counter() + self.max_wait_s)
                continue
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            try:
                take(await asyncio.wait_for(self._queue.get(), remaining))
            except TimeoutError:
                break
        return batch

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        computing: asyncio.Task | None = None
        try:
            while True:
                batch = await self._next_batch(computing)
                live = [p for p in batch if not p.future.done()]  # timed-out or abandoned requests are skipped
                if not live:
                    self._held = 0
                    continue
                observations, params = [p.observation for p in live], [p.params for p in live]
                try:  # host work while the previous batch still computes
                    prepared = await loop.run_in_executor(self._prepare_executor, self.worker.prepare_batch,
                                                          observations, params)
                except Exception:  # noqa: BLE001  (workers return a failure as the prepared batch: a worker bug)
                    log.exception("the batch worker failed preparing a batch")
                    self._held = 0
                    for p in live:
                        if not p.future.done():
                            p.future.set_exception(RequestError(INTERNAL_FAILURE, code="INTERNAL"))
                    continue
                if computing is not None:
                    await computing
                self._held = 0
                if all(p.future.done() for p in live):  # all timed out while prepared ahead: none reaches the model
                    continue
                computing = loop.create_task(self._compute(live, observations, params, prepared))
        finally:
            if computing is not None and not computing.done():
                computing.cancel()

    async def _compute(self, live: list[_Pending], observations: list, params: list, prepared: Any) -> None:
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        try:
            results = await loop.run_in_executor(self._executor, self.worker.run_prepared, prepared, observations,
                                                 params)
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
                p.future.set_exception(RequestError(INTERNAL_FAILURE, code="INTERNAL"))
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
