"""Api keys on every transport, SIGTERM draining, and client reconnects."""

import signal
import threading
import time

import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cofact_client import ServerUnavailableError, UnauthenticatedError
from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.websocket_policy import WebsocketPolicy


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory, launch_server):
    s = launch_server(tmp_path_factory.mktemp("keyed"), "--api-key", "s3cret")
    yield s
    s.stop()


def test_api_key_is_required_on_every_transport(keyed_server, make_libero_observation):
    with pytest.raises(UnauthenticatedError):
        WebsocketPolicy("127.0.0.1", keyed_server.port, connect_timeout_s=5)
    with pytest.raises(UnauthenticatedError):
        WebsocketPolicy("127.0.0.1", keyed_server.port, api_key="wrong", connect_timeout_s=5)
    with pytest.raises(Exception, match="401"):
        WebsocketClientPolicy("127.0.0.1", keyed_server.port)
    assert WebsocketClientPolicy("127.0.0.1", keyed_server.port, api_key="s3cret").infer(
        make_libero_observation())["actions"].shape == (10, 7)
    with pytest.raises(UnauthenticatedError):
        GrpcPolicy("127.0.0.1", keyed_server.grpc_port, connect_timeout_s=5)
    with GrpcPolicy("127.0.0.1", keyed_server.grpc_port, api_key="s3cret") as client:
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    assert keyed_server.get("/v1/metadata")[0] == 401
    assert keyed_server.get("/v1/metadata", {"Authorization": "Api-Key s3cret"})[0] == 200
    assert keyed_server.get("/healthz")[0] == 200  # probes stay open
    assert keyed_server.metric('cofact_request_failure_total{reason="UNAUTHENTICATED"') >= 4


def test_sigterm_finishes_in_flight_work_then_exits_and_clients_reconnect(tmp_path, launch_server,
                                                                          make_libero_observation):
    first = launch_server(tmp_path, "--max-batch", "4")
    port = first.port
    client = WebsocketPolicy("127.0.0.1", port, connect_timeout_s=60)
    assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    answered, failed = [], []

    def steady(i):
        with WebsocketPolicy("127.0.0.1", port) as c:
            try:
                answered.append(c.infer(make_libero_observation(seed=i), seed=i))
            except Exception as exc:  # noqa: BLE001
                failed.append(exc)

    threads = [threading.Thread(target=steady, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    time.sleep(0.3)  # requests are queued or computing
    first.proc.send_signal(signal.SIGTERM)
    for t in threads:
        t.join(60)
    assert first.proc.wait(60) == 0
    assert len(answered) == 6 and not failed  # accepted before SIGTERM: all answered
    assert "shutting down" in first.log()

    second = launch_server(tmp_path, port=port)
    try:
        # the old session was closed by the server; the client reconnects on its own
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    finally:
        client.close()
        second.stop()


def test_client_waits_for_the_server_then_gives_up_clearly(tmp_path, launch_server, make_libero_observation):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailableError, match=f"no policy server at ws://127.0.0.1:{port}"):
        WebsocketPolicy("127.0.0.1", port, connect_timeout_s=1.0)
    assert time.monotonic() - t0 < 5
    # started late: the client's backoff covers the server's start-up
    box = {}
    waiter = threading.Thread(target=lambda: box.update(c=WebsocketPolicy("127.0.0.1", port, connect_timeout_s=90)))
    waiter.start()
    late = launch_server(tmp_path, port=port, wait=False)
    try:
        waiter.join(100)
        assert box["c"].infer(make_libero_observation())["actions"].shape == (10, 7)
        box["c"].close()
    finally:
        late.stop()
