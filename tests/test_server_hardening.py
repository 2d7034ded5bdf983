"""Malformed requests, unauthenticated peers and bad settings: each a one-line refusal to its sender only."""

import grpc
import numpy as np
import pytest

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.grpc_policy import GrpcPolicy

BAD_DTYPES = [("T", b""), ("S0", b""), ("U0", b""), ("(-1,)f4", b"\0" * 32), ("(2,)f4", b"\0" * 64), ("<c8", b"")]


def test_grpc_refuses_dtypes_off_the_allow_list(server, make_libero_observation):
    """Every dtype off the allow-list is INVALID_ARGUMENT naming the field, counted, and a stream goes on."""
    before = server.metric('cofact_request_failure_total{reason="INVALID_ARGUMENT",transport="grpc"}')
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        stub = policy_pb2_grpc.PolicyStub(channel)
        requests = []
        for dtype, data in BAD_DTYPES:
            req = GrpcPolicy.request(make_libero_observation())
            req.observation["observation/state"].CopyFrom(policy_pb2.Tensor(dtype=dtype, shape=[8], data=data))
            with pytest.raises(grpc.RpcError) as err:
                stub.Infer(req, timeout=10)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (dtype, err.value.details())
            assert "observation/state" in err.value.details() and "dtype" in err.value.details()
            requests.append(req)
        requests.append(GrpcPolicy.request(make_libero_observation()))
        replies = list(stub.StreamInfer(iter(requests), timeout=60))
    assert [r.error.code for r in replies] == ["INVALID_ARGUMENT"] * len(BAD_DTYPES) + [""]
    assert list(replies[-1].actions.shape) == [10, 7]
    after = server.metric('cofact_request_failure_total{reason="INVALID_ARGUMENT",transport="grpc"}')
    assert after - before == 2 * len(BAD_DTYPES)
    assert "Traceback" not in server.log()


def test_ragged_and_odd_values_get_an_error_frame_and_the_session_goes_on(server, make_libero_observation):
    """Values taken from the wire go through one checked conversion: ragged lists, strings, nested maps."""
    import websockets.sync.client
    from openpi_client import msgpack_numpy

    good = make_libero_observation()
    bad_values = [("observation/state", [1, [2, 3]]), ("observation/state", ["a"] * 8),
                  ("observation/state", [{"x": 1}] * 8), ("cofact", {"mode": ["opg"]}),
                  ("cofact", {"rtc": {"prefix_actions": [[1.0], [1.0, 2.0]], "delay": 0, "horizon": 1}})]
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None) as ws:
        ws.recv()  # metadata
        for key, value in bad_values:
            ws.send(msgpack_numpy.packb({**good, key: value}))
            reply = ws.recv(timeout=30)
            assert isinstance(reply, str) and reply.startswith("INVALID_ARGUMENT: "), (key, value, reply)
            assert key in reply and "\n" not in reply, reply
        ws.send(msgpack_numpy.packb(good))
        assert msgpack_numpy.unpackb(ws.recv(timeout=60))["actions"].shape == (10, 7)
    assert "Exception in ASGI application" not in server.log()


def test_a_stream_survives_unparsable_and_oversized_messages(server, make_libero_observation):
    """Invalid UTF-8 in the prompt is refused in the handler; an oversized request is refused by the client's
    stream helper before it is sent (gRPC itself would end the stream on its declared length)."""
    good = GrpcPolicy.request(make_libero_observation(prompt="AAAA pick")).SerializeToString()
    torn = good.replace(b"AAAA pick", b"\xff\xfeAA pick")
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        call = channel.stream_stream("/cofact.v1.Policy/StreamInfer", request_serializer=lambda b: b,
                                     response_deserializer=policy_pb2.InferResponse.FromString)
        replies = list(call(iter([good, torn, b"\x0a\x05", good]), timeout=60))
    assert [r.WhichOneof("result") for r in replies] == ["actions", "error", "error", "actions"]
    assert replies[1].error.code == "INVALID_ARGUMENT" and "parse" in replies[1].error.message

    from cofact_client import PolicyError
    big = make_libero_observation()
    big["observation/image"] = np.zeros((600, 600, 3), np.uint8)  # 1.08 MB, over the fixture's 1 MB
    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:
        out = list(client.stream([make_libero_observation(), big, make_libero_observation()], errors="yield"))
    assert isinstance(out[1], PolicyError) and "RESOURCE_EXHAUSTED" in str(out[1]) and "limit" in str(out[1])
    assert [type(o) for o in (out[0], out[2])] == [dict, dict]


@pytest.fixture(scope="module")
def small(tmp_path_factory, launch_server):
    """A server with few slots: 6 connections/calls, 3 unfinished ones per peer address, 4 in all."""
    s = launch_server(tmp_path_factory.mktemp("small"), "--max-connections", "6", "--max-pending-per-peer", "3",
                      "--max-pending", "4", "--handshake-timeout-s", "30",
                      "--max-message-mb", "1", "--max-inflight-mb", "2")
    yield s
    s.stop()


def _half_head(port, source="127.0.0.1"):
    import socket

    sock = socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(source, 0))
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n")  # never finished
    return sock


def _closed_within(sock, seconds):
    sock.settimeout(seconds)
    try:
        return sock.recv(4096) is not None  # b"" (closed) or the 503
    except TimeoutError:
        return False
    except OSError:
        return True


@pytest.mark.slow
def test_unauthenticated_peers_hold_a_bounded_number_of_slots(small, make_libero_observation):
    import socket
    import time

    import websockets.sync.client
    from openpi_client import msgpack_numpy

    held = [_half_head(small.port) for _ in range(3)]
    extra = [_half_head(small.port) for _ in range(5)]
    other_peer = [_half_head(small.port, "127.0.0.2") for _ in range(2)]  # the 4th and 5th unfinished in all
    try:
        assert [_closed_within(s, 3.0) for s in extra] == [True] * 5  # beyond 3 per peer: closed at once
        assert [_closed_within(s, 1.0) for s in other_peer] == [False, False]
        # the 5th in all evicted the oldest of the address holding the most
        assert [_closed_within(s, 1.0) for s in held] == [True, False, False]
        for path in ("/healthz", "/readyz"):  # probes are never refused for lack of slots
            assert small.get(path)[0] == 200
        other_peer.pop().close()
        other_peer.pop().close()
        time.sleep(0.3)
        sock = socket.create_connection(("127.0.0.1", small.port), timeout=5, source_address=("127.0.0.3", 0))
        with websockets.sync.client.connect(f"ws://127.0.0.1:{small.port}", sock=sock) as ws:  # a third address
            ws.recv()
            ws.send(msgpack_numpy.packb(make_libero_observation()))
            assert msgpack_numpy.unpackb(ws.recv(timeout=60))["actions"].shape == (10, 7)
    finally:
        for s in held + extra + other_peer:
            s.close()

    import queue
    import threading

    streams, gates = [], []
    with grpc.insecure_channel(f"127.0.0.1:{small.grpc_port}") as channel:
        stub = policy_pb2_grpc.PolicyStub(channel)

        def silent(gate):  # a stream that sends what the gate lets through, and stays open until None
            while (item := gate.get()) is not None:
                yield item

        for _ in range(4):
            gates.append(queue.Queue())
            streams.append(stub.StreamInfer(silent(gates[-1]), timeout=60))
        # the 4th silent stream from one peer is refused at once: whichever of the 4 the server saw last
        deadline = time.monotonic() + 10
        while not any(s.done() for s in streams) and time.monotonic() < deadline:
            time.sleep(0.05)
        ended = [i for i, s in enumerate(streams) if s.done()]
        assert len(ended) == 1, f"streams ended: {ended} (one of 4 should be refused at once)"
        refused = streams[ended[0]]
        assert refused.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "127.0.0.1" in refused.details()
        kept = [i for i in range(4) if i != ended[0]]
        request = GrpcPolicy.request(make_libero_observation())
        answered = []  # streams that sent a request hold a call slot each: with all 6 taken, /readyz says so
        for gate, stream in ((gates[i], streams[i]) for i in kept):
            gate.put(request)
            answered.append(next(stream))
        extra_streams = []
        for _ in range(3):
            gates.append(queue.Queue())
            gates[-1].put(request)
            extra_streams.append(stub.StreamInfer(silent(gates[-1]), timeout=60))
            next(extra_streams[-1])
        status, body = small.get("/readyz")
        assert status == 503 and "gRPC call slot" in body, (status, body)
        with pytest.raises(grpc.RpcError) as full:  # and a further call is refused, saying why
            stub.Infer(request, timeout=30)
        assert full.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "call slot" in full.value.details()
        for gate, stream in zip(gates, streams + extra_streams):
            gate.put(None)
            stream.cancel()
        threading.Event().wait(0.5)
        assert small.get("/readyz")[0] == 200


def _raw_websocket(port, source="127.0.0.1"):
    import socket

    sock = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(65536)
    return sock  # the metadata frame follows; _close_code reads past it


def _masked_binary_header(length):
    import struct

    return b"\x82\xff" + struct.pack("!Q", length) + b"\0\0\0\0"


def _close_code(sock, wait_s):
    """The close code the server sent (None: still open after wait_s)."""
    import struct

    sock.settimeout(wait_s)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except TimeoutError:
        return None
    except OSError:
        pass
    at = data.rfind(b"\x88")
    return struct.unpack("!H", data[at + 2:at + 4])[0] if at >= 0 and len(data) >= at + 4 else -1


@pytest.mark.slow
def test_frames_are_refused_on_their_declared_length_and_in_flight_memory_is_bounded(small):
    """The small server: 1 MB messages, 2 MB of partly received frames in all."""
    for declared in (2 << 20, 100 << 20):  # twice the limit (within any slack a transport limit might have), 100 MB
        big = _raw_websocket(small.port)
        big.sendall(_masked_binary_header(declared))  # declares it, sends none of it
        assert _close_code(big, 5.0) == 1009, declared  # refused on the header, not after buffering it
        big.close()
    partial = [_raw_websocket(small.port, f"127.0.0.{i}") for i in (4, 5, 6)]
    for sock in partial:  # each 0.9 MB of a 1 MB frame: the third goes beyond the 2 MB budget
        sock.sendall(_masked_binary_header(1 << 20) + b"x" * 900_000)
    codes = [_close_code(sock, 2.0) for sock in partial]
    assert codes.count(1013) == 1 and codes.count(None) == 2, codes
    assert small.get("/healthz")[0] == 200
    for sock in partial:
        sock.close()


BAD_SETTINGS = [
    (["--max-message-mb", "inf"], "--max-message-mb: must be in (0, 1024]"),
    (["--max-message-mb", "4096"], "--max-message-mb: must be in (0, 1024]"),
    (["--handshake-timeout-s", "inf"], "--handshake-timeout-s: must be in (0, 86400]"),
    (["--idle-timeout-s", "1e9"], "--idle-timeout-s: must be in (0, 86400]"),
    (["--port", "99999"], "--port: must be in [0, 65535]"),
    (["--port", "-1"], "--port: must be in [0, 65535]"),
    (["--grpc-port", "165587"], "--grpc-port: must be in [-1, 65535]"),
    (["--grpc-port", "-5"], "--grpc-port: must be in [-1, 65535]"),
    (["--max-wait-ms", "inf"], "--max-wait-ms: must be in [0, 10000]"),
    (["--max-batch", "0"], "--max-batch: must be in [1, 4096]"),
    (["--mode", "opgg"], "--mode: invalid choice: 'opgg'"),
    (["--gamma", "25"], "--gamma: must be in [0, 20]"),
    (["--device", "cuda:0"], "no CUDA GPU is available"),
    (["--api-key", "abc\n"], "a trailing newline?"),
]


@pytest.mark.parametrize(("argv", "message"), BAD_SETTINGS, ids=[" ".join(a) for a, _ in BAD_SETTINGS])
def test_every_bad_setting_is_one_line_and_exit_2(argv, message, capsys):
    import torch

    from cofact_server.serving import cli

    if argv[0] == "--device" and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(SystemExit) as done:
        cli.main([*argv, "--port", "0", "--grpc-port", "-1"] if argv[0] not in ("--port", "--grpc-port") else argv)
    err = capsys.readouterr().err
    assert done.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_the_api_key_from_the_environment_is_checked_too(monkeypatch, capsys):
    from cofact_server.serving import cli

    monkeypatch.setenv("COFACT_API_KEY", "abc\n")
    with pytest.raises(SystemExit) as done:
        cli.main(["--port", "0", "--grpc-port", "-1"])
    assert done.value.code == 2 and "COFACT_API_KEY" in capsys.readouterr().err


def test_a_real_server_with_a_newline_in_its_api_key_exits_2_before_it_serves(tmp_path, launch_server, monkeypatch):
    """COFACT_API_KEY=$'abc\\n' (a key file read with its newline) is refused at start-up in one line, rather than a
    server starting that no client can authenticate to (a header cannot carry the newline)."""
    import time

    monkeypatch.setenv("COFACT_API_KEY", "abc\n")
    s = launch_server(tmp_path, wait=False)
    try:
        deadline = time.monotonic() + 120
        while s.proc.poll() is None and time.monotonic() < deadline:
            assert not s.ready(), f"cofact-serve started with an api key no client can send:\n{s.log()}"
            time.sleep(0.2)
    finally:
        s.stop()
    lines = s.log().strip().splitlines()
    assert s.proc.returncode == 2 and len(lines) == 1, s.log()
    assert "COFACT_API_KEY" in lines[0] and "trailing newline" in lines[0]


def test_the_server_publishes_the_parameter_ranges_it_checks_against(server):
    from cofact_client.cli_args import check_params_against_metadata
    from cofact_client.metadata import ServerMetadata
    from cofact_client.vocabulary import PARAMETER_RANGES
    from cofact_server.model.params import CofactParams, InvalidParams

    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:
        meta = ServerMetadata.from_wire(client.get_server_metadata())
    assert {k: tuple(v) for k, v in meta.parameter_ranges.items()} == dict(PARAMETER_RANGES)
    assert meta.max_message_bytes == 1 << 20
    assert meta.noise_scale == 1.0  # pi0.5's own sampling unless --noise-scale says otherwise
    for name, (_lo, hi) in meta.parameter_ranges.items():
        assert check_params_against_metadata({name: hi}, meta) is None
        assert "outside this server's range" in check_params_against_metadata({name: hi + 0.5}, meta)
        with pytest.raises(InvalidParams, match=f"cofact.{name}"):
            CofactParams(**{name: hi + 0.5})
