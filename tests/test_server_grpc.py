"""cofact-serve over gRPC (cofact.v1.Policy), and the committed stubs against the proto."""

import subprocess
import sys
from pathlib import Path

import grpc
import numpy as np
import pytest

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client import InvalidRequestError, ServerUnavailableError
from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.tensors import to_proto
from cofact_server.model.params import CofactParams

ROOT = Path(__file__).resolve().parents[1]


def test_infer_metadata_and_stream(server, tiny_engine, make_libero_observation, to_engine_observation):
    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:
        assert client.metadata["chunk_size"] == 10
        obs = make_libero_observation(seed=9)
        reply = client.infer(obs, mode="opg", gamma=2.5, beta=0.2, seed=77)
        local = tiny_engine.predict([to_engine_observation(obs)], [CofactParams("opg", 2.5, 0.2, 77)])[0]
        np.testing.assert_allclose(reply["actions"], local, atol=1e-5)
        assert reply["cofact"] == {"mode": "opg", "gamma": 2.5, "beta": pytest.approx(0.2), "seed": 77}
        replies = list(client.stream([make_libero_observation(seed=s) for s in range(3)], seed=5))
        assert [r["request_id"] for r in replies] == ["0", "1", "2"]
        assert all(r["actions"].shape == (10, 7) for r in replies)


def test_typed_metadata(server):
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        meta = policy_pb2_grpc.PolicyStub(channel).GetMetadata(policy_pb2.MetadataRequest(), timeout=10)
    assert (meta.policy_type, meta.action_dim, meta.state_dim) == ("cofact_pi05", 7, 8)
    assert meta.defaults.mode == "opg" and meta.observation_keys["observation/state"] == "observation.state"


def test_invalid_argument_names_the_field(server, make_libero_observation):
    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:
        obs = make_libero_observation()
        obs["observation/state"] = np.zeros(3, np.float32)
        with pytest.raises(InvalidRequestError, match=r"observation/state: expected shape \[8\]"):
            client.infer(obs)
        with pytest.raises(InvalidRequestError, match="cofact.mode"):
            client.infer(make_libero_observation(), mode="bogus")
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)


def test_malformed_tensor_and_oversized_message(server, make_libero_observation):
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}",
                               options=[("grpc.max_send_message_length", 64 << 20)]) as channel:
        stub = policy_pb2_grpc.PolicyStub(channel)
        req = GrpcPolicy.request(make_libero_observation())
        req.observation["observation/state"].CopyFrom(policy_pb2.Tensor(dtype="<f4", shape=[8], data=b"xx"))
        with pytest.raises(grpc.RpcError) as err:
            stub.Infer(req, timeout=10)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "need 32 bytes" in err.value.details()
        big = GrpcPolicy.request(make_libero_observation())
        big.observation["observation/image"].CopyFrom(to_proto(np.zeros((1024, 1024, 3), np.uint8)))
        with pytest.raises(grpc.RpcError) as err:
            stub.Infer(big, timeout=10)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_no_server_is_a_clear_error():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ServerUnavailableError, match="no gRPC policy server"):
        GrpcPolicy("127.0.0.1", port, connect_timeout_s=0.5)


def test_committed_stubs_match_the_proto(tmp_path):
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{ROOT / 'protos'}", f"--python_out={tmp_path}",
                    f"--grpc_python_out={tmp_path}", f"--pyi_out={tmp_path}",
                    str(ROOT / "protos/cofact/v1/policy.proto")], check=True)
    for name in ("policy_pb2.py", "policy_pb2_grpc.py", "policy_pb2.pyi"):
        generated = (tmp_path / "cofact/v1" / name).read_text()
        committed = (ROOT / "client/cofact/v1" / name).read_text()
        assert generated == committed, f"client/cofact/v1/{name} is stale: run `make protos`"


def test_a_stream_answers_every_request_in_order_and_survives_bad_ones(server, make_libero_observation):
    nan_state = make_libero_observation(seed=1)
    nan_state["observation/state"] = np.full(8, np.nan, np.float32)
    good = [make_libero_observation(seed=s) for s in range(3)]
    sequence = [good[0], nan_state, good[1], "short bytes", good[2]]

    def requests():
        for i, obs in enumerate(sequence):
            if isinstance(obs, str):
                req = GrpcPolicy.request(make_libero_observation(), str(i))
                req.observation["observation/state"].CopyFrom(policy_pb2.Tensor(dtype="<f4", shape=[8], data=b"xx"))
                yield req
            else:
                yield GrpcPolicy.request(obs, str(i))

    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        replies = list(policy_pb2_grpc.PolicyStub(channel).StreamInfer(requests(), timeout=60))
    assert [r.request_id for r in replies] == ["0", "1", "2", "3", "4"]
    assert [r.WhichOneof("result") for r in replies] == ["actions", "error", "actions", "error", "actions"]
    assert replies[1].error.code == "INVALID_ARGUMENT" and "observation/state: contains NaN" in replies[1].error.message
    assert replies[3].error.code == "INVALID_ARGUMENT" and "need 32 bytes, got 2" in replies[3].error.message

    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:
        observations = [good[0], nan_state, good[1]]
        items = list(client.stream(observations, errors="yield", seed=3))
        assert isinstance(items[1], InvalidRequestError) and "contains NaN" in str(items[1])
        assert [i["actions"].shape for i in (items[0], items[2])] == [(10, 7), (10, 7)]
        it = client.stream(observations, seed=3)  # errors="raise": the refused request ends the iteration
        assert next(it)["actions"].shape == (10, 7)
        with pytest.raises(InvalidRequestError, match="contains NaN"):
            next(it)


@pytest.mark.parametrize("shape, data, message", [
    ([2**62, 2**62, 4], b"", "is too large"),  # int64 products wrap around to 0 here
    ([2**40, 2**40, 3], b"0123456789", "is too large"),
    ([2**20, 2**20, 3], b"0123456789", f"need {3 * 2**40} bytes, got 10"),
    ([1] * 40, b"\0", "40 dimensions"),
])
def test_huge_shapes_are_refused_in_python_integers(server, make_libero_observation, shape, data, message):
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        req = GrpcPolicy.request(make_libero_observation())
        req.observation["observation/image"].CopyFrom(policy_pb2.Tensor(dtype="|u1", shape=shape, data=data))
        with pytest.raises(grpc.RpcError) as err:
            policy_pb2_grpc.PolicyStub(channel).Infer(req, timeout=10)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert message in err.value.details() and "observation/image" in err.value.details()
    assert "Unexpected" not in err.value.details()


@pytest.mark.slow
def test_a_second_server_on_a_busy_port_is_refused_in_one_line(server, make_libero_observation):
    from cofact_server.serving.launch import free_port

    for flags, what in ((["--port", str(server.port), "--grpc-port", str(free_port())], "websocket/HTTP"),
                        (["--port", str(free_port()), "--grpc-port", str(server.grpc_port)], "gRPC")):
        done = subprocess.run([sys.executable, "-m", "cofact_server.serving.cli", *flags], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 2, done.stderr
        assert done.stderr.splitlines() == [done.stderr.strip()]  # one line, no traceback
        assert done.stderr.startswith(f"cofact-serve: cannot listen for {what} on 127.0.0.1:")
    with GrpcPolicy("127.0.0.1", server.grpc_port) as client:  # the first server still has the port to itself
        before = server.metric("cofact_request_success_total")
        for seed in range(4):
            client.infer(make_libero_observation(seed=seed))
        assert server.metric("cofact_request_success_total") - before == 4
