"""Handshake and idle timeouts, the connection limit and /metrics access, against a real cofact-serve."""

import socket
import threading
import time

import pytest
import websockets.sync.client
from websockets.exceptions import InvalidStatus

from cofact_client.websocket_policy import WebsocketPolicy

pytestmark = pytest.mark.slow

KEY = "k3y"
HANDSHAKE_S, IDLE_S, MAX_CONNECTIONS = 1.0, 3.0, 6


@pytest.fixture(scope="module")
def guarded(tmp_path_factory, launch_server):
    s = launch_server(tmp_path_factory.mktemp("guarded"), "--api-key", KEY, "--metrics-public",
                      "--handshake-timeout-s", str(HANDSHAKE_S), "--idle-timeout-s", str(IDLE_S),
                      "--max-connections", str(MAX_CONNECTIONS))
    yield s
    s.stop()


def raw_websocket(port: int) -> socket.socket:
    """A websocket whose handshake is done by hand, so the test decides exactly what the peer sends next."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=15)
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                 b"Authorization: Api-Key " + KEY.encode() + b"\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def wait_for_close(sock: socket.socket, t0: float, out: dict, name: str) -> None:
    """Read until the server closes the connection; record when, and what it sent."""
    received = b""
    try:
        while chunk := sock.recv(65536):
            received += chunk
    except OSError as exc:  # a reset is a close too
        received += repr(exc).encode()
    out[name] = (time.monotonic() - t0, received)


def test_stalled_peers_are_dropped_while_others_are_served(guarded, make_libero_observation):
    t0 = time.monotonic()
    half_head = socket.create_connection(("127.0.0.1", guarded.port), timeout=15)
    half_head.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
    silent_grpc = socket.create_connection(("127.0.0.1", guarded.grpc_port), timeout=15)  # no HTTP/2 preface
    idle_ws = raw_websocket(guarded.port)
    half_frame = raw_websocket(guarded.port)
    half_frame.sendall(b"\x82\xfe\x01\x00" + b"\0\0\0\0" + b"x" * 10)  # a masked 256-byte frame, 10 bytes of it
    closed: dict = {}
    watchers = [threading.Thread(target=wait_for_close, args=(s, t0, closed, name))
                for s, name in ((half_head, "half_head"), (silent_grpc, "silent_grpc"), (idle_ws, "idle_ws"),
                                (half_frame, "half_frame"))]
    for w in watchers:
        w.start()
    served = 0
    with WebsocketPolicy("127.0.0.1", guarded.port, api_key=KEY) as client:
        while time.monotonic() - t0 < IDLE_S + 1.5:  # a well-behaved client is served all along
            assert client.infer(make_libero_observation(seed=served))["actions"].shape == (10, 7)
            served += 1
    for w in watchers:
        w.join(15)
    assert served >= 1  # every request was answered (an error would have raised)
    assert set(closed) == {"half_head", "silent_grpc", "idle_ws", "half_frame"}
    for name in ("half_head", "silent_grpc"):
        assert HANDSHAKE_S - 0.2 < closed[name][0] < HANDSHAKE_S + 3.0, (name, closed[name][0])
    for name in ("idle_ws", "half_frame"):  # the idle timeout, then at most the handshake timeout for the close
        assert IDLE_S - 0.2 < closed[name][0] < IDLE_S + HANDSHAKE_S + 3.0, (name, closed[name][0])
    assert b"\x88" in closed["idle_ws"][1] and b"\x03\xe9idle for 3 s" in closed["idle_ws"][1]  # close 1001


def _connect_when_admitted(port: int, deadline_s: float) -> WebsocketPolicy:
    end = time.monotonic() + deadline_s
    while True:
        try:
            return WebsocketPolicy("127.0.0.1", port, api_key=KEY, connect_timeout_s=5)
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(0.05)


def test_connections_beyond_the_limit_get_503_until_one_leaves(guarded, make_libero_observation):
    holders = [raw_websocket(guarded.port) for _ in range(MAX_CONNECTIONS)]
    try:
        with pytest.raises(InvalidStatus) as refused:
            websockets.sync.client.connect(f"ws://127.0.0.1:{guarded.port}", open_timeout=5,
                                           additional_headers={"Authorization": f"Api-Key {KEY}"})
        assert refused.value.response.status_code == 503
        assert b"too many connections (limit 6)" in refused.value.response.body
        holders.pop().close()
        client = _connect_when_admitted(guarded.port, deadline_s=10.0)  # the server notices the close in its own time
        with client:
            assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    finally:
        for h in holders:
            h.close()


def test_metrics_public_opens_only_metrics(guarded):
    status, text = guarded.get("/metrics")
    assert status == 200 and "cofact_request_success_total" in text
    assert guarded.get("/v1/metadata")[0] == 401  # the api key still guards everything else
