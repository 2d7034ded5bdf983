"""DynamicBatcher scheduling on its own (the run function stands in for the policy worker)."""

import asyncio
import threading
import time

import numpy as np
import pytest

from cofact_server.model.params import CofactParams
from cofact_server.serving.batcher import DynamicBatcher, FunctionWorker
from cofact_server.serving.schema import RequestError


def echo_run(delay=0.0, calls=None):
    def run(observations, params):
        if calls is not None:
            calls.append(len(observations))
        time.sleep(delay)
        return [np.full((2, 2), o["x"], np.float32) for o in observations]
    return FunctionWorker(run)


def test_concurrent_requests_share_batches_and_get_their_own_results():
    calls = []

    async def main():
        b = DynamicBatcher(echo_run(0.05, calls), max_batch=8, max_wait_s=0.02)
        b.start()
        results = await asyncio.gather(*(b.submit({"x": i}, CofactParams()) for i in range(20)))
        await b.close()
        return results

    results = asyncio.run(main())
    assert [float(r.actions[0, 0]) for r in results] == list(range(20))
    assert max(calls) == 8 and sum(calls) == 20 and len(calls) <= 4


def test_max_batch_one_is_serial():
    calls = []

    async def main():
        b = DynamicBatcher(echo_run(0.0, calls), max_batch=1, max_wait_s=0.05)
        b.start()
        await asyncio.gather(*(b.submit({"x": i}, CofactParams()) for i in range(5)))
        await b.close()

    asyncio.run(main())
    assert calls == [1] * 5


async def until(condition, timeout_s: float = 10.0) -> None:
    """Yield to the event loop until condition() holds (the batcher's own pace, not a guessed sleep)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        await asyncio.sleep(0.001)


def test_full_queue_answers_overloaded_at_once():
    release, computing = threading.Event(), threading.Event()

    def blocked(observations, params):
        computing.set()
        release.wait(10)
        return [np.zeros(1)] * len(observations)

    async def main():
        b = DynamicBatcher(FunctionWorker(blocked), max_batch=1, max_wait_s=0.0, max_queue=2)
        b.start()
        first = asyncio.ensure_future(b.submit({"x": 0}, CofactParams()))
        await until(computing.is_set)
        queued = [asyncio.ensure_future(b.submit({"x": i}, CofactParams())) for i in (1, 2)]
        await until(lambda: b.queued == 2)
        with pytest.raises(RequestError) as err:  # while the model is still blocked: the answer cannot wait for it
            await asyncio.wait_for(b.submit({"x": 3}, CofactParams()), 5.0)
        assert err.value.code == "RESOURCE_EXHAUSTED" and not release.is_set()
        release.set()
        await asyncio.gather(first, *queued)
        await b.close()

    asyncio.run(main())


def test_timed_out_request_is_dropped_before_it_reaches_the_model():
    calls = []

    async def main():
        b = DynamicBatcher(echo_run(0.2, calls), max_batch=1, max_wait_s=0.0)
        b.start()
        first = asyncio.ensure_future(b.submit({"x": 0}, CofactParams()))
        await until(lambda: calls == [1])  # the first is computing
        with pytest.raises(RequestError) as err:
            await b.submit({"x": 1}, CofactParams(), timeout_s=0.05)
        assert err.value.code == "DEADLINE_EXCEEDED"
        await first
        last = await b.submit({"x": 2}, CofactParams())  # queued after the timed-out one, so it passed it by
        assert float(last.actions[0, 0]) == 2
        await b.close()

    asyncio.run(main())
    assert calls == [1, 1]  # the timed-out request never ran


def test_one_bad_request_fails_alone():
    from cofact_server.serving.worker import PolicyWorker

    class Engine:
        def prepare(self, observations, params):
            if any(o["x"] < 0 for o in observations):
                raise ValueError("negative x")
            return [o["x"] for o in observations]

        def run_prepared(self, prepared):
            return [np.full((2, 2), x, np.float32) for x in prepared]

    worker = PolicyWorker(Engine(), spec=None, defaults=CofactParams())
    out = worker.run_batch([{"x": 1}, {"x": -1}, {"x": 2}], [CofactParams()] * 3)
    assert float(out[0][0, 0]) == 1 and isinstance(out[1], ValueError) and float(out[2][0, 0]) == 2


def test_drain_stops_accepting_and_waits_for_in_flight():
    async def main():
        b = DynamicBatcher(echo_run(0.1), max_batch=2, max_wait_s=0.0)
        b.start()
        pending = [asyncio.ensure_future(b.submit({"x": i}, CofactParams())) for i in range(3)]
        await until(lambda: b.inflight == 3)
        await b.drain(5)
        assert all(p.done() and not p.exception() for p in pending)
        with pytest.raises(RequestError) as err:
            await b.submit({"x": 9}, CofactParams())
        assert err.value.code == "UNAVAILABLE"
        await b.close()

    asyncio.run(main())
