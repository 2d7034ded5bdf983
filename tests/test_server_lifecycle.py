"""Api keys on every transport, SIGTERM draining, and client reconnects."""

import signal
import threading
import time

import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cofact_client import ServerUnavailableError, UnauthenticatedError
from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.websocket_policy import WebsocketPolicy

pytestmark = pytest.mark.slow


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
    assert keyed_server.get("/readyz")[0] == 200
    status, body = keyed_server.get("/metrics")  # it names the checkpoint: not for strangers
    assert status == 401 and "cofact_model_info" not in body and "checkpoint" not in body
    key = {"Authorization": "Api-Key s3cret"}
    assert keyed_server.metric('cofact_request_failure_total{reason="UNAUTHENTICATED",transport="ws"', key) >= 2
    assert keyed_server.metric('cofact_request_failure_total{reason="UNAUTHENTICATED",transport="http"', key) >= 1


def test_no_schema_or_docs_route_is_served_with_or_without_the_key(keyed_server):
    """FastAPI's /openapi.json would describe every route to anyone; it is not served, nor /docs or /redoc."""
    key = {"Authorization": "Api-Key s3cret"}
    for path in ("/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"):
        for headers in (None, key):
            status, body = keyed_server.get(path, headers)
            assert status == 404 and "/v1/metadata" not in body, (path, headers, status, body[:200])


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
    deadline = time.monotonic() + 30  # until the server has accepted all six (queued, computing or answered)
    while first.metric("cofact_inflight_requests") + len(answered) < 6 and time.monotonic() < deadline:
        time.sleep(0.01)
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


@pytest.mark.timeout(900)  # two server starts; on a loaded machine each can take minutes
def test_grpc_client_recovers_within_2s_of_readiness_and_idle_sigterm_is_prompt(tmp_path, launch_server,
                                                                                  make_libero_observation):
    from cofact_client import PolicyError
    from cofact_server.serving.launch import free_port

    port, grpc_port = free_port(), free_port()
    first = launch_server(tmp_path, port=port, grpc_port=grpc_port)
    client = GrpcPolicy("127.0.0.1", grpc_port, recv_timeout_s=60)
    assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    first.stop(signal.SIGKILL)
    successes, stop = [], threading.Event()

    def keep_asking():  # a robot that keeps asking through the outage
        while not stop.is_set():
            try:
                client.infer(make_libero_observation())
                successes.append(time.monotonic())
            except PolicyError:
                time.sleep(0.05)

    asker = threading.Thread(target=keep_asking)
    asker.start()
    second = launch_server(tmp_path, port=port, grpc_port=grpc_port, wait=False)
    try:
        while not second.ready():
            assert second.proc.poll() is None, second.log()
            time.sleep(0.05)
        ready_at = time.monotonic()
        while not successes and time.monotonic() - ready_at < 30:
            time.sleep(0.05)
        stop.set()
        asker.join(60)
        assert successes and successes[0] - ready_at < 2.0, f"first success {successes[0] - ready_at:.1f} s after ready"
        # idle clients on every transport, one of them in an open StreamInfer session
        ws = WebsocketPolicy("127.0.0.1", port)
        stream_items = []
        feed = threading.Event()

        def observations():
            yield make_libero_observation()
            feed.wait(30)

        def stream():
            try:
                stream_items.extend(client.stream(observations(), errors="yield"))
            except PolicyError as exc:  # the server going away ends the session
                stream_items.append(exc)

        streamer = threading.Thread(target=stream)
        streamer.start()
        while not stream_items:
            time.sleep(0.05)
        t0 = time.monotonic()
        assert second.stop(timeout_s=30) == 0
        took = time.monotonic() - t0
        assert took < 2.0, f"idle SIGTERM took {took:.1f} s"
        feed.set()
        streamer.join(10)
        ws.close()
    finally:
        stop.set()
        client.close()
        second.stop(signal.SIGKILL)


def test_grpc_calls_a_draining_server_cancels_are_server_unavailable(tmp_path, launch_server, make_libero_observation):
    """Calls keep arriving while SIGTERM drains the server and gRPC stops: whatever refuses them (the batcher,
    the not-ready service, gRPC cancelling the calls its stop catches, the closed port), a GrpcPolicy raises
    ServerUnavailableError for each, never a bare PolicyError."""
    from cofact_client import PolicyError

    server = launch_server(tmp_path)
    errors: list[PolicyError] = []
    answered = [0]
    lock = threading.Lock()

    def hammer():
        with GrpcPolicy("127.0.0.1", server.grpc_port, connect_timeout_s=1.0) as client:
            while True:
                try:
                    client.infer(make_libero_observation())
                    answered[0] += 1
                except PolicyError as exc:
                    with lock:
                        errors.append(exc)
                    if server.proc.poll() is not None:  # gone: the last error is the lost connection
                        return

    threads = [threading.Thread(target=hammer) for _ in range(8)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    server.proc.send_signal(signal.SIGTERM)
    assert server.proc.wait(60) == 0
    for t in threads:
        t.join(60)
    assert answered[0] > 0 and errors
    assert [f"{type(e).__name__}: {e}" for e in errors if not isinstance(e, ServerUnavailableError)] == []


def test_probes_answer_head_as_they_answer_get(keyed_server):
    """Load balancers probe with HEAD: 200 and the GET's headers, no body, no key needed."""
    import http.client

    for path in ("/healthz", "/readyz"):
        conn = http.client.HTTPConnection("127.0.0.1", keyed_server.port, timeout=10)
        conn.request("HEAD", path)
        reply = conn.getresponse()
        assert (reply.status, reply.read()) == (200, b""), (path, reply.status)
        assert reply.getheader("content-type") == "application/json"
        conn.close()


KEY_HEADERS = [  # (headers, accepted): the one rule, on every transport
    ([("Authorization", "Api-Key s3cret")], True),
    ([("authorization", "s3cret")], True),  # the bare key
    ([("X-Api-Key", "s3cret")], True),
    ([("Authorization", "Api-Key wrong"), ("X-Api-Key", "s3cret")], False),  # Authorization, when sent, decides
    ([("Authorization", ""), ("X-Api-Key", "s3cret")], False),
    ([("Authorization", "Api-Key s3cret"), ("Authorization", "Api-Key wrong")], False),  # several: refused
    ([("Authorization", "Api-Key wrong"), ("Authorization", "Api-Key s3cret")], False),
    ([("X-Api-Key", "s3cret"), ("X-Api-Key", "s3cret")], False),
]


def test_one_api_key_header_rule_on_every_transport(keyed_server):
    import http.client

    import grpc
    import websockets.sync.client
    from websockets.exceptions import InvalidStatus

    from cofact.v1 import policy_pb2, policy_pb2_grpc

    def over_http(headers):
        conn = http.client.HTTPConnection("127.0.0.1", keyed_server.port, timeout=10)
        conn.putrequest("GET", "/v1/metadata")
        for name, value in headers:
            conn.putheader(name, value)
        conn.endheaders()
        reply = conn.getresponse()
        body = reply.read().decode()
        conn.close()
        return reply.status == 200, body

    def over_websocket(headers):
        try:
            with websockets.sync.client.connect(f"ws://127.0.0.1:{keyed_server.port}", open_timeout=10,
                                                additional_headers=headers) as ws:
                ws.recv(timeout=10)
                return True, ""
        except InvalidStatus as exc:
            return False, exc.response.body.decode()

    def over_grpc(headers):
        with grpc.insecure_channel(f"127.0.0.1:{keyed_server.grpc_port}") as channel:
            try:
                policy_pb2_grpc.PolicyStub(channel).GetMetadata(
                    policy_pb2.MetadataRequest(), timeout=10, metadata=[(k.lower(), v) for k, v in headers])
                return True, ""
            except grpc.RpcError as exc:
                assert exc.code() == grpc.StatusCode.UNAUTHENTICATED, exc
                return False, exc.details()

    for headers, accepted in KEY_HEADERS:
        for transport in (over_http, over_websocket, over_grpc):
            ok, why = transport(headers)
            assert ok == accepted, (transport.__name__, headers, why)
            if sum(name.lower() == headers[0][0].lower() for name, _ in headers) > 1:
                assert "more than one" in why, (transport.__name__, headers, why)


def test_readyz_is_503_from_the_moment_the_drain_starts(tmp_path, launch_server, make_libero_observation):
    """A request waits for its batch (--max-wait-ms 3000) while SIGTERM drains: /readyz is 503 from the drain's
    first moment, while the request in flight is still answered."""
    server = launch_server(tmp_path, "--max-batch", "8", "--max-wait-ms", "3000")
    answered = []
    asker = threading.Thread(target=lambda: answered.append(
        WebsocketPolicy("127.0.0.1", server.port).infer(make_libero_observation())))
    asker.start()
    deadline = time.monotonic() + 30
    while server.metric("cofact_inflight_requests") < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    server.proc.send_signal(signal.SIGTERM)
    while "shutting down" not in server.log() and time.monotonic() < deadline:
        time.sleep(0.01)
    probes = []
    while not answered and server.proc.poll() is None:
        try:
            probes.append(server.get("/readyz"))
        except OSError:
            break
        time.sleep(0.05)
    asker.join(30)
    assert server.proc.wait(60) == 0 and answered and answered[0]["actions"].shape == (10, 7)
    assert probes and {status for status, _ in probes} == {503}, probes[:3]
    assert '"status":"draining"' in probes[0][1]
