"""cofact_lab.serve_load.closed_loop, the one closed-loop load generator of bench/bench_serve.py and the GPU check's
serve step, against a real cofact-serve on loopback: each client sends its own request, replies before the warm-up's
end are not counted, and a client's failure is reported, not hidden."""

import threading

import pytest

from cofact_lab.gpu_check import MODES, TASKS, mixed_requests
from cofact_lab.serve_load import closed_loop, default_request

pytestmark = pytest.mark.slow


def test_each_client_sends_its_own_observation_and_parameters(server, make_libero_observation):
    sent, lock = {}, threading.Lock()

    def request(i: int) -> tuple[dict, dict]:
        with lock:
            sent[i] = sent.get(i, 0) + 1
        return make_libero_observation(seed=i), {"mode": ("none", "opg")[i % 2], "gamma": 1.5, "seed": i}

    r = closed_loop(server.port, 3, 1.0, request, warmup_s=0.3)
    assert sent == {0: 1, 1: 1, 2: 1}  # one request built per client, sent for the whole loop
    assert r["clients"] == 3 and r["requests"] >= 3 and r["throughput_rps"] == r["requests"] / 1.0
    assert 1 <= r["mean_batch"] <= 3 and 0 < r["p50_ms"] <= r["p99_ms"]


def test_a_failing_client_fails_the_measurement(server):
    def request(i: int) -> tuple[dict, dict]:
        obs, params = default_request(i)
        return obs, ({**params, "mode": "no-such-mode"} if i == 1 else params)

    with pytest.raises(RuntimeError, match=r"^1 client\(s\) failed: .*no-such-mode"):
        closed_loop(server.port, 2, 0.5, request, warmup_s=0.0)


def test_the_gpu_checks_mixed_requests_cycle_prompt_lengths_and_modes():
    metadata = {"image_keys": ["a", "b"], "state_key": "s", "state_dim": 7, "prompt_key": "p"}
    request = mixed_requests(metadata, (8, 6))
    (obs0, p0), (obs1, p1) = request(0), request(1)
    assert obs0["a"].shape == (8, 6, 3) and obs0["s"].shape == (7,) and obs0["p"] == TASKS[0]
    assert obs1["p"] == TASKS[1 % len(TASKS)] and (obs0["a"] != obs1["a"]).any()
    modes = list(MODES.values())
    assert (p0["mode"], p1["mode"]) == (modes[0].mode, modes[1 % len(modes)].mode) and (p0["seed"], p1["seed"]) == (0, 1)
    assert (request(0)[0]["a"] == obs0["a"]).all()  # seeded per client
