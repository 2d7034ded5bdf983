"""Peers without the api key cannot lock a client with it out, on either port: calls opened as headers only,
probes held open, full pending bounds and HTTP/2 rapid resets (raw HTTP/2 peers from cofact_lab.h2_attacks)."""

import socket
import threading
import time

import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy

from cofact_client import PolicyError
from cofact_client.grpc_policy import GrpcPolicy
from cofact_lab.h2_attacks import H2Peer, rapid_reset

pytestmark = pytest.mark.slow

KEY = "k3y"
MAX_CONNECTIONS, PER_PEER, PENDING = 8, 3, 6


@pytest.fixture(scope="module")
def keyed(tmp_path_factory, launch_server):
    """A keyed server with few slots: 8 connections/calls, 3 unfinished ones per address, 6 in all."""
    s = launch_server(tmp_path_factory.mktemp("keyed"), "--api-key", KEY, "--max-connections", str(MAX_CONNECTIONS),
                      "--max-pending-per-peer", str(PER_PEER), "--max-pending", str(PENDING),
                      "--handshake-timeout-s", "30")
    yield s
    s.stop()


def keyed_websocket_reply(port: int, observation: dict, source: str = "127.0.0.1") -> dict:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", sock=sock, open_timeout=10,
                                        additional_headers={"Authorization": f"Api-Key {KEY}"}) as ws:
        ws.recv(timeout=10)  # metadata
        ws.send(msgpack_numpy.packb(observation))
        return msgpack_numpy.unpackb(ws.recv(timeout=30))


def timed_keyed_grpc_calls(port: int, observation: dict, n: int = 3) -> list[float]:
    """Seconds each of n keyed Infer calls took (a refusal raises)."""
    took = []
    with GrpcPolicy("127.0.0.1", port, api_key=KEY, connect_timeout_s=10, recv_timeout_s=30) as client:
        for _ in range(n):
            t0 = time.monotonic()
            assert client.infer(observation)["actions"].shape == (10, 7)
            took.append(time.monotonic() - t0)
    return took


def test_grpc_calls_opened_as_headers_only_cannot_lock_out_a_keyed_client(keyed, make_libero_observation):
    """300 calls opened as HEADERS only without a key, and 300 keyed calls whose message declares 1000 bytes and
    sends 5, each on one connection (opened again as the server ends them): the server refuses a call without the
    key at its headers and an unfinished one beyond its address's share, a client with the key is served meanwhile
    and /readyz agrees."""
    bare = H2Peer("127.0.0.1", keyed.grpc_port, source="127.0.0.2")
    partial = H2Peer("127.0.0.1", keyed.grpc_port, source="127.0.0.3")
    try:
        bare_calls = bare.open_calls(300)
        partial_calls = partial.open_calls(300, declared=1000, sent=b"x" * 5, api_key=KEY)
        time.sleep(1.0)
        assert keyed.get("/readyz")[0] == 200
        took = timed_keyed_grpc_calls(keyed.grpc_port, make_libero_observation())
        print(f"keyed Infer while 600 unfinished calls were opened: {', '.join(f'{t * 1e3:.0f}' for t in took)} ms")
        assert len(bare_calls) == 300 and len(partial_calls) == 300
        deadline = time.monotonic() + 10  # refused at its headers, answered a second later (see REFUSAL_DELAY_S)
        while bare.live_streams() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert bare.live_streams() == 0, "every call without the key is refused"
        assert len(bare.reset_streams | bare.ended_streams) == 300
        assert partial.live_streams() <= PER_PEER, "an address holds at most its share of unfinished calls"
        assert not bare.closed.is_set() and not partial.closed.is_set()  # calls refused, connections kept
    finally:
        bare.close()
        partial.close()


def test_a_completed_probe_does_not_make_a_connection_trusted(keyed, make_libero_observation):
    """Connections that each send one complete GET /healthz and stay open (within the keep-alive time) do not
    fill --max-connections: each is answered, then closed, and a client with the key is served meanwhile."""
    probes = []
    try:
        answers = []
        for _ in range(3 * MAX_CONNECTIONS):  # one after another, each answered before the next opens
            sock = socket.create_connection(("127.0.0.1", keyed.port), timeout=10)
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            probes.append(sock)
            data = b""
            while b'{"status":"ok"}' not in data and (chunk := sock.recv(4096)):
                data += chunk
            answers.append(data)
        assert all(a.startswith(b"HTTP/1.1 200") for a in answers), answers[:3]
        reply = keyed_websocket_reply(keyed.port, make_libero_observation())  # within uvicorn's 5 s keep-alive
        assert reply["actions"].shape == (10, 7)
        assert all(b"connection: close" in a.lower() for a in answers)
        assert all(_closed(sock, 2.0) for sock in probes)
    finally:
        for sock in probes:
            sock.close()


def _half_open_head(port: int, source: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
    return sock


def _closed(sock: socket.socket, wait_s: float) -> bool:
    sock.settimeout(wait_s)
    try:
        return sock.recv(4096) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def test_a_full_pending_bound_evicts_the_oldest_of_the_busiest_address(keyed, make_libero_observation):
    """All --max-pending unfinished connections (or gRPC calls) taken from two addresses: a newcomer from a third
    address is admitted, and the oldest unfinished one of the address holding the most is closed for it."""
    heads = [_half_open_head(keyed.port, "127.0.0.2") for _ in range(PER_PEER)]
    heads += [_half_open_head(keyed.port, "127.0.0.3") for _ in range(PENDING - PER_PEER - 1)]
    time.sleep(0.3)
    heads.append(_half_open_head(keyed.port, "127.0.0.3"))  # the last of the bound
    try:
        assert not any(_closed(s, 0.2) for s in heads)
        assert keyed_websocket_reply(keyed.port, make_libero_observation(), "127.0.0.4")["actions"].shape == (10, 7)
        assert [_closed(s, 2.0) for s in heads] == [True] + [False] * (PENDING - 1)  # .2 held the most
    finally:
        for s in heads:
            s.close()

    peers = [H2Peer("127.0.0.1", keyed.grpc_port, source=source) for source in ("127.0.0.2", "127.0.0.3")]
    try:  # keyed streams that never send their first request, 3 per address: every pending slot taken
        first = [peer.open_calls(PER_PEER, method="/cofact.v1.Policy/StreamInfer", declared=1000, sent=b"x",
                                 api_key=KEY) for peer in peers]
        time.sleep(0.5)
        assert [peer.live_streams() for peer in peers] == [PER_PEER, PER_PEER]
        with GrpcPolicy("127.0.0.1", keyed.grpc_port, api_key=KEY, connect_timeout_s=10, recv_timeout_s=30) as c:
            assert [r["actions"].shape for r in c.stream([make_libero_observation()])] == [(10, 7)]
        time.sleep(0.5)
        ended = [sorted(set(calls) & (peer.reset_streams | peer.ended_streams)) for peer, calls in zip(peers, first)]
        assert ended in ([[first[0][0]], []], [[], [first[1][0]]]), ended  # one oldest call of an address
    finally:
        for peer in peers:
            peer.close()


def test_a_rapid_reset_burst_on_one_connection_cancels_nothing_elsewhere(keyed, make_libero_observation):
    """20,000 HEADERS + RST_STREAM pairs on one connection while 8 keyed clients call: none of theirs fails."""
    failures, answered, burst = [], [], {}

    def keyed_client(seed):
        with GrpcPolicy("127.0.0.1", keyed.grpc_port, api_key=KEY, connect_timeout_s=10, recv_timeout_s=60) as c:
            while "done" not in burst:
                try:
                    c.infer(make_libero_observation(seed=seed))
                    answered.append(seed)
                except PolicyError as exc:
                    failures.append(f"{type(exc).__name__}: {exc}")

    clients = [threading.Thread(target=keyed_client, args=(i,)) for i in range(8)]
    for c in clients:
        c.start()
    try:
        burst.update(rapid_reset("127.0.0.1", keyed.grpc_port, count=20_000))
    finally:
        burst["done"] = True
        for c in clients:
            c.join(60)
    print(f"rapid reset: {burst}; {len(answered)} keyed calls answered, {len(failures)} failed")
    assert burst["sent"] > 1000 and answered
    assert failures == []
    assert "Traceback" not in keyed.log()
