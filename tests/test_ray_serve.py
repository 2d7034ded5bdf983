"""cofact-serve --ray: two Ray Serve replicas behind the same endpoints, on a local Ray instance."""

import json
import signal
import threading
import time

import numpy as np
import psutil
import pytest

from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.websocket_policy import WebsocketPolicy
from cofact_server.model.params import CofactParams

pytestmark = pytest.mark.ray


def replica_processes():
    return [p for p in psutil.process_iter(["cmdline"])
            if any("ServeReplica:cofact:PolicyReplica" in part for part in (p.info["cmdline"] or []))]


@pytest.fixture(scope="module")
def ray_server(tmp_path_factory, launch_server):
    s = launch_server(tmp_path_factory.mktemp("ray"), "--ray", "--replicas", "2", "--num-cpus-per-replica", "0.5")
    yield s
    s.stop()


def replica_batches(server):
    _, text = server.get("/metrics")
    counts = {}
    for line in text.splitlines():
        if line.startswith("cofact_batch_size_count{replica="):
            rid = line.split('"')[1]
            counts[rid] = float(line.rsplit(" ", 1)[1])
    return counts


def test_replicas_answer_like_the_single_process_server_and_spread_unary_requests(
        ray_server, tiny_engine, make_libero_observation, to_engine_observation):
    status, body = ray_server.get("/readyz")
    ready = json.loads(body)
    assert status == 200 and len(ready["replicas"]) == 2
    # each replica's own queue, as it posted it; the front's figure is their sum
    assert ready["queued"] == sum(r["queued"] for r in ready["replicas"].values() if r["ready"])
    assert all(isinstance(r["queued"], int) for r in ready["replicas"].values())
    with GrpcPolicy("127.0.0.1", ray_server.grpc_port) as client:
        assert client.metadata["replicas"] == 2
        for i in range(12):
            obs = make_libero_observation(seed=i)
            reply = client.infer(obs, mode="opg", gamma=2.0, beta=0.15, seed=i)
            local = tiny_engine.predict([to_engine_observation(obs)], [CofactParams("opg", 2.0, 0.15, i)])[0]
            np.testing.assert_allclose(reply["actions"], local, atol=1e-5)
    time.sleep(2.5)  # replicas report their metrics every second
    counts = replica_batches(ray_server)
    assert len(counts) == 2 and all(c > 0 for c in counts.values())  # unary requests reached both


def test_a_killed_replica_costs_its_clients_nothing(ray_server, tiny_engine, make_libero_observation,
                                                    to_engine_observation):
    errors, done = [], []
    stop = threading.Event()
    # expected answers computed here, once: lerobot's processor steps keep per-call state, so one
    # engine must not be called from several threads (the server calls it from one worker thread)
    observations = [make_libero_observation(seed=50 + i) for i in range(4)]
    expected = [tiny_engine.predict([to_engine_observation(o)], [CofactParams("cfg", 1.5, 0.0, i)])[0]
                for i, o in enumerate(observations)]

    def client(i):
        try:
            with WebsocketPolicy("127.0.0.1", ray_server.port, recv_timeout_s=60) as c:
                n = 0
                while not stop.is_set() or n < 3:
                    reply = c.infer(observations[i], mode="cfg", gamma=1.5, beta=0.0, seed=i)
                    np.testing.assert_allclose(reply["actions"], expected[i], atol=1e-5)
                    n += 1
                done.append(n)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    victims = replica_processes()
    assert len(victims) == 2
    victims[0].send_signal(signal.SIGKILL)
    time.sleep(4.0)
    stop.set()
    for t in threads:
        t.join(120)
    assert not errors, errors[:2]
    assert len(done) == 4
    deadline = time.monotonic() + 60  # Serve brings the replica back
    while time.monotonic() < deadline and len(replica_processes()) < 2:
        time.sleep(0.5)
    assert len(replica_processes()) == 2
