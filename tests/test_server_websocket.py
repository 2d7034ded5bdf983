"""cofact-serve over websocket, against the real openpi-client package and our own client."""

import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cofact_client import DeadlineExceededError, InvalidRequestError, OverloadedError, ServerUnavailableError
from cofact_client.websocket_policy import WebsocketPolicy
from cofact_server.model.params import CofactParams


def test_unmodified_openpi_client_gets_actions(server, make_libero_observation):
    client = WebsocketClientPolicy("127.0.0.1", server.port)
    meta = client.get_server_metadata()
    assert meta["action_dim"] == 7 and meta["observation_keys"]["observation/image"] == "observation.images.image"
    reply = client.infer(make_libero_observation())
    assert reply["actions"].shape == (10, 7) and reply["actions"].dtype == np.float32
    assert {"infer_ms", "queue_ms", "total_ms", "batch_size"} <= set(reply["server_timing"])
    assert reply["cofact"]["mode"] == "opg" and reply["cofact"]["beta"] == pytest.approx(0.15)  # server defaults


def test_metadata_is_the_typed_document_every_client_reads(server, make_libero_observation):
    from cofact_client.metadata import MetadataError, ServerMetadata

    meta = ServerMetadata.from_wire(WebsocketClientPolicy("127.0.0.1", server.port).get_server_metadata())
    assert meta.image_keys == ("observation/image", "observation/wrist_image")
    assert (meta.state_key, meta.prompt_key, meta.cofact_key) == ("observation/state", "prompt", "cofact")
    assert (meta.action_dim, meta.chunk_size, meta.state_dim) == (7, 10, 8)
    assert meta.defaults.mode == "opg" and meta.defaults.beta == pytest.approx(0.15)
    assert set(meta.modes) == {"none", "opg", "cfg", "add", "sub"}
    # a request built only from the document is served
    obs = make_libero_observation()
    request = {meta.image_keys[0]: obs["observation/image"], meta.image_keys[1]: obs["observation/wrist_image"],
               meta.state_key: obs["observation/state"], meta.prompt_key: obs["prompt"], meta.cofact_key: {"mode": "none"}}
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        assert client.infer(request)["actions"].shape == (meta.chunk_size, meta.action_dim)
    with pytest.raises(MetadataError, match="missing image_keys"):
        ServerMetadata.from_wire({k: v for k, v in meta.to_wire().items() if k != "image_keys"})
    assert ServerMetadata.from_wire({**meta.to_wire(), "added_later": 1}).extra == {"added_later": 1}


def test_wire_result_equals_in_process_result(server, tiny_engine, make_libero_observation, to_engine_observation):
    obs = make_libero_observation(seed=5)
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        reply = client.infer(obs, mode="cfg", gamma=1.5, beta=0.1, seed=42)
    local = tiny_engine.predict([to_engine_observation(obs)], [CofactParams("cfg", 1.5, 0.1, 42)])[0]
    np.testing.assert_allclose(reply["actions"], local, atol=1e-5)


def test_concurrent_clients_are_batched_and_each_gets_its_own_result(server, tiny_engine, make_libero_observation,
                                                                     to_engine_observation):
    modes = [("none", 0.0, 0.0), ("opg", 2.0, 0.15), ("cfg", 1.5, 0.0), ("add", 0.5, 0.1), ("sub", 0.7, 0.0),
             ("opg", 3.0, 0.0), ("none", 0.0, 0.2), ("opg", 1.0, 1.0)]
    batches_before = server.metric("cofact_batch_size_count")
    results, errors = {}, []

    def run(i):
        try:
            with WebsocketPolicy("127.0.0.1", server.port) as client:
                obs = make_libero_observation(seed=100 + i, prompt=["pick the blue ball", "open the drawer"][i % 2])
                mode, gamma, beta = modes[i]
                results[i] = [(obs, client.infer(obs, mode=mode, gamma=gamma, beta=beta, seed=i)) for _ in range(3)]
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    batches = server.metric("cofact_batch_size_count") - batches_before
    assert batches < 24  # 24 requests took fewer model calls: requests shared batches
    assert max(r["server_timing"]["batch_size"] for rs in results.values() for _, r in rs) > 1
    for i, rs in results.items():
        local = tiny_engine.predict([to_engine_observation(rs[0][0])], [CofactParams(*modes[i], seed=i)])[0]
        for _, reply in rs:
            np.testing.assert_allclose(reply["actions"], local, atol=1e-5)


@pytest.mark.parametrize("mutate, field", [
    (lambda o: o.pop("observation/image"), "observation/image: missing"),
    (lambda o: o.update({"observation/wrist_image": o["observation/wrist_image"].astype(np.int32)}),
     "observation/wrist_image: expected dtype uint8"),
    (lambda o: o.update({"observation/image": o["observation/image"][:, :, :2]}), "observation/image: expected shape"),
    (lambda o: o.update({"observation/state": np.zeros(5, np.float32)}), r"observation/state: expected shape \[8\]"),
    (lambda o: o.update({"observation/state": np.array([np.nan] * 8, np.float32)}), "observation/state: contains NaN"),
    (lambda o: o.update({"cofact": {"mode": "magic"}}), "cofact.mode: unknown mode"),
    (lambda o: o.update({"cofact": {"gamma": 50.0}}), "cofact.gamma: 50.0 is outside"),
    (lambda o: o.update({"cofact": {"beta": -0.1}}), "cofact.beta"),
    (lambda o: o.pop("prompt"), "prompt: missing"),
])
def test_bad_input_gets_an_error_naming_the_field_and_the_session_goes_on(server, make_libero_observation,
                                                                          mutate, field):
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        obs = make_libero_observation()
        mutate(obs)
        with pytest.raises(InvalidRequestError, match=field):
            client.infer(obs)
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)


def test_undecodable_text_and_oversized_frames_get_clear_errors(server, make_libero_observation):
    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None, legacy=True)
    msgpack_numpy.unpackb(ws.recv(timeout=10))
    ws.send(b"\xc1\xc1 not msgpack")
    assert ws.recv(timeout=10).startswith("INVALID_ARGUMENT: undecodable msgpack frame")
    ws.send("a text frame")
    assert "expected a binary msgpack frame" in ws.recv(timeout=10)
    ws.send(msgpack.packb({b"__ndarray__": True, b"data": b"123", b"dtype": "<f4", b"shape": [2]}))
    assert "need 8 bytes, got 3" in ws.recv(timeout=10)
    ws.send(msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}))
    assert "refused dtype '|O'" in ws.recv(timeout=10)
    ws.send(msgpack_numpy.packb(make_libero_observation()))
    assert isinstance(ws.recv(timeout=30), bytes)  # the session still serves
    ws.close()
    big = make_libero_observation()
    big["observation/image"] = np.zeros((1024, 1024, 3), np.uint8)  # 3 MB > the 1 MB limit of this server
    with WebsocketPolicy("127.0.0.1", server.port) as client:  # refused before sending; the session goes on
        with pytest.raises(OverloadedError, match="exceeds the server's limit of 1048576 bytes"):
            client.infer(big)
        assert client.infer(make_libero_observation())["actions"].shape == (10, 7)


def test_client_disconnecting_mid_batch_costs_the_others_nothing(server, make_libero_observation):
    frame = msgpack_numpy.packb(make_libero_observation())
    for _ in range(4):
        ws = websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None, legacy=True)
        ws.recv(timeout=10)
        ws.send(frame)
        ws.close()  # gone before its answer
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        for _ in range(3):
            assert client.infer(make_libero_observation())["actions"].shape == (10, 7)
    assert server.proc.poll() is None


def test_receive_timeout_closes_the_session_so_a_late_reply_is_never_taken(server, tiny_engine,
                                                                           make_libero_observation,
                                                                           to_engine_observation):
    client = WebsocketPolicy("127.0.0.1", server.port, recv_timeout_s=0.001)
    with pytest.raises(DeadlineExceededError):
        client.infer(make_libero_observation(seed=1), seed=1)
    client._recv_timeout_s = 30.0
    obs = make_libero_observation(seed=2)
    reply = client.infer(obs, seed=2, mode="none", beta=0.0)
    local = tiny_engine.predict([to_engine_observation(obs)], [CofactParams("none", 2.0, 0.0, 2)])[0]
    np.testing.assert_allclose(reply["actions"], local, atol=1e-5)
    client.close()


def test_health_readiness_metrics_metadata_over_plain_http(server):
    assert server.get("/healthz") == (200, '{"status":"ok"}')
    assert server.get("/readyz")[0] == 200
    status, text = server.get("/metrics")
    assert status == 200
    for name in ("cofact_request_success_total", "cofact_request_failure_total", "cofact_queue_duration_seconds",
                 "cofact_compute_duration_seconds", "cofact_request_duration_seconds", "cofact_batch_size",
                 "cofact_inflight_requests", "cofact_queued_requests", "cofact_model_info"):
        assert name in text
    status, body = server.get("/v1/metadata")
    assert status == 200 and '"policy_type":"cofact_pi05"' in body


def test_huge_ndarray_shapes_get_a_clear_error_and_the_session_goes_on(server, make_libero_observation):
    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", max_size=None, legacy=True)
    msgpack_numpy.unpackb(ws.recv(timeout=10))
    for shape, data, message in (([2**62, 2**62, 4], b"", "is too large"),  # wraps around to 0 in int64
                                 ([2**20, 2**20, 3], b"0123456789", f"need {3 * 2**40} bytes, got 10"),
                                 ([2**64 - 1, 0], b"", "is too large")):
        obs = make_libero_observation()
        frame = msgpack.packb({**{k: v for k, v in obs.items() if k != "observation/image"},
                               "observation/image": {b"__ndarray__": True, b"data": data, b"dtype": "|u1",
                                                     b"shape": shape}},
                              default=lambda o: msgpack_numpy.pack_array(o))
        ws.send(frame)
        reply = ws.recv(timeout=10)
        assert reply.startswith("INVALID_ARGUMENT: ") and message in reply, reply
    ws.send(msgpack_numpy.packb(make_libero_observation()))
    assert isinstance(ws.recv(timeout=30), bytes)
    ws.close()


def test_a_policy_closed_while_a_request_is_in_flight_does_not_reconnect(server, make_libero_observation, caplog):
    """A background request (the real-time broker's) whose owner closes the policy ends with ServerUnavailable:
    it neither reconnects behind the owner's back nor logs into a stream that may be gone."""
    policy = WebsocketPolicy("127.0.0.1", server.port)
    outcome = []

    def request():
        try:
            outcome.append(policy.infer(make_libero_observation(), mode="opg", beta=0.15))
        except Exception as exc:  # noqa: BLE001  (the assertion below names it)
            outcome.append(exc)

    caplog.set_level("WARNING", logger="cofact_client.websocket_policy")
    thread = threading.Thread(target=request)
    thread.start()
    time.sleep(0.05)  # the request is out; the server takes longer than this to answer an OPG + CCR one
    policy.close()
    thread.join(30)
    assert isinstance(outcome[0], ServerUnavailableError), outcome
    assert policy._ws is None and "reconnecting" not in caplog.text
    assert policy.infer(make_libero_observation())["actions"].shape[1] == 7  # the owner may use it again
    policy.close()
