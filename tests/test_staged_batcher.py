"""DynamicBatcher with a worker that has a preparation stage: the next batch's host work overlaps the model's."""

import asyncio
import threading
import time

import numpy as np

from cofact_server.model.params import CofactParams
from cofact_server.serving.batcher import BatchWorker, DynamicBatcher


class StagedWorker(BatchWorker):
    def __init__(self, compute_s=0.3):
        self.compute_s = compute_s
        self.spans: list[tuple[str, str, float, float]] = []  # (stage, thread, start, end)

    def prepare_batch(self, observations, params):
        start = time.perf_counter()
        time.sleep(0.05)
        self.spans.append(("prepare", threading.current_thread().name, start, time.perf_counter()))
        return [o["x"] for o in observations]

    def run_prepared(self, prepared, observations, params):
        start = time.perf_counter()
        time.sleep(self.compute_s)
        self.spans.append(("compute", threading.current_thread().name, start, time.perf_counter()))
        return [np.full((2, 2), x, np.float32) for x in prepared]


def test_the_next_batch_is_prepared_on_its_own_thread_while_the_model_computes():
    worker = StagedWorker()

    async def main():
        b = DynamicBatcher(worker, max_batch=2, max_wait_s=0.0)
        b.start()
        results = await asyncio.gather(*(b.submit({"x": i}, CofactParams()) for i in range(4)))
        await b.close()
        return results

    results = asyncio.run(main())
    assert [float(r.actions[0, 0]) for r in results] == [0, 1, 2, 3] and [r.batch_size for r in results] == [2] * 4
    prepares = [s for s in worker.spans if s[0] == "prepare"]
    computes = [s for s in worker.spans if s[0] == "compute"]
    assert len(prepares) == len(computes) == 2
    assert {s[1] for s in prepares}.isdisjoint({s[1] for s in computes})  # two threads, the model on one
    assert prepares[0][3] <= computes[0][2] and prepares[1][3] < computes[0][3]  # batch 2 prepared during batch 1
    assert computes[1][2] >= computes[0][3]  # one batch on the model at a time


def test_a_failed_preparation_fails_only_its_batch():
    class Failing(StagedWorker):
        def prepare_batch(self, observations, params):
            return ValueError("bad image") if any(o["x"] == 1 for o in observations) else super().prepare_batch(
                observations, params)

        def run_prepared(self, prepared, observations, params):
            if isinstance(prepared, Exception):
                return [prepared] * len(observations)
            return super().run_prepared(prepared, observations, params)

    async def main():
        b = DynamicBatcher(Failing(0.01), max_batch=1, max_wait_s=0.0)
        b.start()
        results = await asyncio.gather(*(b.submit({"x": i}, CofactParams()) for i in range(3)), return_exceptions=True)
        await b.close()
        return results

    ok, failed, ok2 = asyncio.run(main())
    assert float(ok.actions[0, 0]) == 0 and float(ok2.actions[0, 0]) == 2
    assert failed.code == "INTERNAL" and "bad image" not in str(failed)  # the exception's text stays in the server


def test_policy_worker_stages_give_run_batch_results_and_isolate_a_bad_request(tiny_engine, make_observations):
    from cofact_server.serving.worker import PolicyWorker

    worker = PolicyWorker(tiny_engine, None, CofactParams())
    obs, params = make_observations(tiny_engine, 3, seed=4), [CofactParams(seed=i) for i in range(3)]
    staged = worker.run_prepared(worker.prepare_batch(obs, params), obs, params)
    for a, b in zip(staged, worker.run_batch(obs, params)):
        np.testing.assert_array_equal(a, b)
    broken = [obs[0], {k: v for k, v in obs[1].items() if k != "observation.state"}, obs[2]]
    prepared = worker.prepare_batch(broken, params)
    assert isinstance(prepared, Exception)
    # both paths isolate the same way: the bad request alone gets an error, the others their answer
    for results in (worker.run_prepared(prepared, broken, params), worker.run_batch(broken, params)):
        assert isinstance(results[1], Exception)
        np.testing.assert_array_equal(results[0], staged[0])
        np.testing.assert_array_equal(results[2], staged[2])
    lone = worker.run_prepared(worker.prepare_batch(broken[1:2], params[1:2]), broken[1:2], params[1:2])
    assert len(lone) == 1 and isinstance(lone[0], Exception)


def test_every_worker_takes_the_one_two_stage_path_a_function_through_function_worker():
    import pytest

    from cofact_server.serving.batcher import FunctionWorker

    with pytest.raises(TypeError, match="FunctionWorker"):
        DynamicBatcher(lambda observations, params: [])
    threads = []

    def run(observations, params):
        threads.append(threading.current_thread().name)
        return [np.zeros((2, 2), np.float32) for _ in observations]

    async def main():
        b = DynamicBatcher(FunctionWorker(run), max_batch=2, max_wait_s=0.0)
        b.start()
        await asyncio.gather(*(b.submit({"x": i}, CofactParams()) for i in range(3)))
        await b.close()

    asyncio.run(main())
    assert threads and all(t.startswith("policy-worker") for t in threads)  # the model's stage, on the model thread


def test_a_request_that_times_out_while_prepared_ahead_never_reaches_the_model():
    import pytest

    from cofact_server.serving.schema import RequestError

    worker = StagedWorker(compute_s=0.5)

    async def main():
        b = DynamicBatcher(worker, max_batch=1, max_wait_s=0.0)
        b.start()
        first = asyncio.ensure_future(b.submit({"x": 0}, CofactParams()))
        while not any(s[0] == "prepare" for s in worker.spans):
            await asyncio.sleep(0.01)
        with pytest.raises(RequestError) as err:  # prepared while the first computes, then out of time
            await b.submit({"x": 1}, CofactParams(), timeout_s=0.2)
        assert err.value.code == "DEADLINE_EXCEEDED"
        await first
        last = await b.submit({"x": 2}, CofactParams())
        await b.close()
        return last

    last = asyncio.run(main())
    assert float(last.actions[0, 0]) == 2
    assert len([s for s in worker.spans if s[0] == "compute"]) == 2  # the first and the last, not the timed-out one
