"""The thin client library: no torch, openpi-compatible codec, chunk execution."""

import subprocess
import sys

import numpy as np
import pytest
from openpi_client import msgpack_numpy

from cofact_client import codec
from cofact_client.errors import InvalidRequestError, OverloadedError, error_from_text
from cofact_client.runtime import ChunkBroker


def test_client_imports_no_torch_and_no_lerobot():
    code = ("import sys, cofact_client, cofact_client.websocket_policy, cofact_client.grpc_policy, "
            "cofact_client.runtime, cofact_client.cli, cofact_client.codec; "
            "bad = [m for m in ('torch', 'lerobot', 'transformers') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_codec_is_byte_compatible_with_openpi():
    obs = {"observation/image": np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
           "observation/state": np.linspace(0, 1, 8, dtype=np.float32), "prompt": "pick", "n": np.int64(3)}
    assert codec.packb(obs) == msgpack_numpy.packb(obs)
    back = codec.unpackb(msgpack_numpy.packb(obs))
    np.testing.assert_array_equal(back["observation/image"], obs["observation/image"])
    assert back["n"] == 3 and back["n"].dtype == np.int64
    theirs = msgpack_numpy.unpackb(codec.packb(obs))
    np.testing.assert_array_equal(theirs["observation/state"], obs["observation/state"])


def test_codec_refuses_object_arrays_both_ways():
    with pytest.raises(ValueError, match="unsupported dtype"):
        codec.packb({"x": np.array([object()], dtype=object)})
    import msgpack

    frame = msgpack.packb({b"__ndarray__": True, b"data": b"\x80\x04N.", b"dtype": "|O", b"shape": [1]})
    with pytest.raises(codec.DecodeError, match="refused dtype"):
        codec.unpackb(frame)


def test_error_frames_map_to_exceptions():
    assert isinstance(error_from_text("INVALID_ARGUMENT: prompt: missing"), InvalidRequestError)
    assert isinstance(error_from_text("RESOURCE_EXHAUSTED: overloaded"), OverloadedError)
    assert "prompt: missing" in str(error_from_text("INVALID_ARGUMENT: prompt: missing"))


@pytest.mark.slow
def test_chunk_broker_replans_every_k_actions_against_the_server(server, make_libero_observation):
    from cofact_client.websocket_policy import WebsocketPolicy

    with WebsocketPolicy("127.0.0.1", server.port) as policy:
        calls = []

        class Counting:
            metadata = policy.metadata

            def infer(self, obs, **kw):
                calls.append(kw)
                return policy.infer(obs, **kw)

            def close(self):
                """The wrapped policy is closed by the with-block."""

        broker = ChunkBroker(Counting(), replan_steps=5, cofact={"mode": "none", "seed": 1})
        actions = [broker.infer(make_libero_observation())["actions"] for _ in range(12)]
        assert len(calls) == 3 and calls[0] == {"mode": "none", "seed": 1}
        assert all(a.shape == (7,) for a in actions)
        first = policy.infer(make_libero_observation(), mode="none", seed=1)["actions"]
        np.testing.assert_allclose(np.stack(actions[:5]), first[:5], atol=1e-5)


@pytest.mark.parametrize("shape, n_bytes, message", [
    ([2**62, 2**62, 4], 0, "too large"),
    ([2**40, 2**40, 0], 0, "too large"),  # numpy itself refuses this shape
    ([3, -1], 0, "malformed shape"),
    ([2, True], 2, "malformed shape"),
    ([4, 2], 7, "need 8 bytes, got 7"),
])
def test_array_sizes_are_checked_in_python_integers(shape, n_bytes, message):
    from cofact_client.arrays import ArrayError, array_from_bytes

    with pytest.raises(ArrayError, match=message):
        array_from_bytes(b"\0" * n_bytes, np.dtype("u1"), shape, "x")
    assert array_from_bytes(b"\0" * 6, np.dtype("<u2"), [3, 1], "x").shape == (3, 1)
    assert array_from_bytes(b"", np.dtype("<f4"), [2**31, 0], "x").shape == (2**31, 0)
