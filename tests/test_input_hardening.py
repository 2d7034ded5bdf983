"""Inputs that used to cost others or reach the model: list frames that starve the event loop, images that resize to
nothing, numpy scalar parameters, empty api keys and zero-byte limits, a checkpoint config's impossible sizes; and the
queue gauge that must follow the queue. Each against a real cofact-serve on loopback where a server is involved."""

import asyncio
import contextlib
import statistics
import threading
import time

import numpy as np
import pytest
import websockets.sync.client

from cofact_client import InvalidRequestError, codec
from cofact_client.arrays import ArrayError, numeric_array
from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.websocket_policy import WebsocketPolicy

KEY = "input-hardening-key"
AUTH = {"Authorization": f"Api-Key {KEY}"}


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory, launch_server):
    """A server with an api key and the default 8 MB frame limit (the session's server allows 1 MB)."""
    s = launch_server(tmp_path_factory.mktemp("keyed"), "--api-key", KEY)
    yield s
    s.stop()


@contextlib.contextmanager
def _raw_session(port: int):
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None,
                                        additional_headers=AUTH) as ws:
        ws.recv(timeout=30)  # metadata
        yield ws


# ------------------------------------------------------------------ item: list frames starve the event loop


def test_decoding_is_bounded_by_the_items_a_request_can_hold():
    """8 MB of one-byte integers as one list, as nested lists or as many maps are refused having decoded almost
    nothing; a real observation decodes under the same bound."""
    bombs = [{"observation/state": [1] * 8_000_000}, {"x": [[[1] * 1000] * 1000] * 8}, {"x": [{}] * 1_000_000},
             {"x": [{i: 0 for i in range(100)} for _ in range(100)]}]
    for bomb in bombs:
        frame = codec.packb(bomb)
        t0 = time.perf_counter()
        with pytest.raises(codec.DecodeError, match="frame refused"):
            codec.unpackb(frame, max_items=4096)
        assert time.perf_counter() - t0 < 0.1  # decoding the whole frame takes 0.2-0.5 s on this machine
    obs = {"observation/image": np.zeros((224, 224, 3), np.uint8), "observation/state": [0.5] * 8, "prompt": "x",
           "cofact": {"rtc": {"prefix_actions": [[0.0] * 7] * 10, "delay": 1, "horizon": 5}}}
    assert codec.unpackb(codec.packb(obs), max_items=4096)["observation/state"] == [0.5] * 8


def test_a_list_is_checked_against_the_shape_before_it_is_converted():
    for value, message in [([1.0] * 3000, "expected shape [8], got a list of 3000 items"),
                           ([[1.0] * 8] * 8, "expected shape [8], got lists nested deeper"),
                           ([[1.0, 2.0]] + [1.0] * 7, "expected shape [8], got lists nested deeper")]:
        with pytest.raises(ArrayError, match=message.replace("[", r"\[").replace("]", r"\]")):
            numeric_array(value, "observation/state", shape=(8,))
    with pytest.raises(ArrayError, match="got a number where a list of 3 belongs"):
        numeric_array([1.0, [1, 2, 3]], "x", shape=(2, 3))
    assert numeric_array([[1, 2, 3], [4, 5, 6]], "x", shape=(2, 3)).shape == (2, 3)


def test_list_frames_are_refused_before_conversion_and_a_keyed_client_is_served_meanwhile(keyed_server,
                                                                                         make_libero_observation):
    """Two connections send `observation/state` as a list of 8 million one-byte integers (8 MB frames), back to
    back: each frame is refused on the list's length, and a keyed client's median latency stays far below the
    seconds it took when each frame was converted on the event loop (5-7 s on this machine)."""
    frame = codec.packb({**make_libero_observation(), "observation/state": [1] * 8_000_000})
    stop, replies = threading.Event(), []

    def attack() -> None:
        with _raw_session(keyed_server.port) as ws:
            while not stop.is_set():
                ws.send(frame)
                replies.append(ws.recv(timeout=120))

    attackers = [threading.Thread(target=attack, daemon=True) for _ in range(2)]
    for t in attackers:
        t.start()
    latencies, health = [], []
    with WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY, recv_timeout_s=120) as policy:
        time.sleep(0.5)
        obs, until = make_libero_observation(), time.monotonic() + 6.0
        while time.monotonic() < until:
            t0 = time.monotonic()
            assert policy.infer(obs)["actions"].shape == (10, 7)
            latencies.append(time.monotonic() - t0)
            t0 = time.monotonic()
            assert keyed_server.get("/healthz")[0] == 200
            health.append(time.monotonic() - t0)
    stop.set()
    for t in attackers:
        t.join(timeout=120)
    assert statistics.median(latencies) < 3.0, (latencies, health)
    assert replies and all(isinstance(r, str) and r.startswith("INVALID_ARGUMENT: frame refused") for r in replies), \
        replies[:2]
    assert "Traceback" not in keyed_server.log()


def test_a_state_list_of_the_wrong_length_is_an_error_naming_the_field(keyed_server, make_libero_observation):
    good = make_libero_observation()
    with _raw_session(keyed_server.port) as ws:
        for state, message in [([0.5] * 3000, "expected shape [8], got a list of 3000 items"),
                               ([[0.5] * 8] * 8, "expected shape [8], got lists nested deeper")]:
            ws.send(codec.packb({**good, "observation/state": state}))
            reply = ws.recv(timeout=30)
            assert reply == f"INVALID_ARGUMENT: observation/state: {message}", reply
        ws.send(codec.packb({**good, "observation/state": [0.5] * 8}))
        assert codec.unpackb(ws.recv(timeout=60))["actions"].shape == (10, 7)


# ------------------------------------------------------------------ item: an image that resizes to a zero side


@pytest.mark.parametrize("shape", [(4096, 8, 3), (8, 4096, 3), (3, 4096, 8)], ids=["tall", "wide", "chw"])
def test_an_image_that_resizes_to_a_zero_side_is_invalid_argument_naming_the_field(keyed_server, shape,
                                                                                    make_libero_observation):
    bad = {**make_libero_observation(), "observation/wrist_image": np.zeros(shape, np.uint8)}
    with WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY) as policy:
        with pytest.raises(InvalidRequestError, match="observation/wrist_image: .* would have a side of 0 pixels"):
            policy.infer(bad)
    grpc_policy = GrpcPolicy("127.0.0.1", keyed_server.grpc_port, api_key=KEY)
    try:
        with pytest.raises(InvalidRequestError, match="observation/wrist_image: .* would have a side of 0 pixels"):
            grpc_policy.infer(bad)
    finally:
        grpc_policy.close()
    # the most extreme aspect ratio that still resizes to a pixel is served
    ok = {**make_libero_observation(), "observation/wrist_image": np.zeros((8, 8 * 224, 3), np.uint8)}
    with WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY) as policy:
        assert policy.infer(ok)["actions"].shape == (10, 7)


def test_clients_sending_such_images_cost_the_others_no_batch_and_log_no_traceback(keyed_server,
                                                                                  make_libero_observation):
    """Two clients send 4096 x 8 images while two others send good requests: every good request is answered, the
    bad ones are refused at the schema check (so no batch fails and is re-run one request at a time)."""
    bad = {**make_libero_observation(), "observation/image": np.zeros((4096, 8, 3), np.uint8)}
    errors, answered = [], []
    before = keyed_server.log().count("Traceback")

    def client(obs, out) -> None:
        with WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY, recv_timeout_s=120) as policy:
            for _ in range(6):
                try:
                    out.append(policy.infer(obs)["server_timing"]["batch_size"])
                except InvalidRequestError as exc:
                    out.append(str(exc))

    threads = [threading.Thread(target=client, args=(bad, errors)) for _ in range(2)]
    threads += [threading.Thread(target=client, args=(make_libero_observation(i), answered)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert len(errors) == 12 and all("would have a side of 0 pixels" in e for e in errors), errors[:2]
    assert len(answered) == 12 and all(isinstance(b, int) for b in answered), answered
    log = keyed_server.log()
    assert log.count("Traceback") == before and "retrying its requests one by one" not in log


def test_an_internal_error_tells_the_client_nothing_of_the_exception():
    from cofact_server.serving.batcher import DynamicBatcher, FunctionWorker
    from cofact_server.serving.schema import RequestError

    def run_batch(observations, params):
        return [RuntimeError("secret path /srv/model.bin: shape mismatch") for _ in observations]

    async def main():
        batcher = DynamicBatcher(FunctionWorker(run_batch), max_batch=2, max_wait_s=0.001)
        batcher.start()
        try:
            with pytest.raises(RequestError) as err:
                await batcher.submit({"x": 1}, None, timeout_s=30)
        finally:
            await batcher.close()
        return err.value

    err = asyncio.run(main())
    assert err.code == "INTERNAL" and "secret" not in str(err) and "logged by the server" in str(err)


# ------------------------------------------------------------------ item: numpy scalar parameters


def test_numpy_scalar_parameters_are_numbers():
    from cofact_server.model.params import CofactParams, InvalidParams

    p = CofactParams().updated({"gamma": np.float32(2.0), "beta": np.float64(0.25), "seed": np.uint64(7)})
    assert (p.gamma, p.beta, p.seed) == (2.0, 0.25, 7)
    assert type(p.gamma) is float and type(p.beta) is float and type(p.seed) is int
    assert CofactParams(gamma=np.int64(3)).gamma == 3.0
    for bad in ({"gamma": np.bool_(True)}, {"seed": np.int64(-1)}, {"gamma": np.float32("nan")},
                {"seed": np.float32(1.0)}, {"gamma": np.float32(25.0)}):
        with pytest.raises(InvalidParams):
            CofactParams().updated(bad)


@pytest.mark.parametrize("transport", ["ws", "grpc"])
def test_numpy_scalar_parameters_are_served_as_the_same_numbers(keyed_server, transport, make_libero_observation):
    obs = make_libero_observation()
    if transport == "ws":
        policy = WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY)
    else:
        policy = GrpcPolicy("127.0.0.1", keyed_server.grpc_port, api_key=KEY)
    try:
        numpy_reply = policy.infer(obs, mode="opg", gamma=np.float32(2.0), beta=np.float64(0.0), seed=np.uint64(7))
        plain_reply = policy.infer(obs, mode="opg", gamma=2.0, beta=0.0, seed=7)
    finally:
        policy.close()
    applied = numpy_reply["cofact"]
    assert (applied["gamma"], applied["beta"], applied["seed"]) == (2.0, 0.0, 7), applied
    np.testing.assert_array_equal(numpy_reply["actions"], plain_reply["actions"])  # the same seed, the same noise


# ------------------------------------------------------------------ item: the queue gauge follows the queue


def test_the_queued_gauge_follows_the_queue():
    """11 requests batched together: while their batch computes the gauge reads what is queued, and once they are
    answered it reads 0 (it used to keep the batch's 11)."""
    from cofact_server.serving.batcher import DynamicBatcher, FunctionWorker
    from cofact_server.serving.metrics import ServerMetrics

    metrics, computing, release = ServerMetrics(), threading.Event(), threading.Event()

    def run_batch(observations, params):
        computing.set()
        release.wait(30)
        return [np.zeros((2, 2), np.float32) for _ in observations]

    def gauge() -> float:
        return metrics.registry.get_sample_value("cofact_queued_requests")

    async def main():
        batcher = DynamicBatcher(FunctionWorker(run_batch), max_batch=16, max_wait_s=0.05, metrics=metrics)
        batcher.start()
        try:
            first = [asyncio.ensure_future(batcher.submit({"x": i}, None, timeout_s=60)) for i in range(11)]
            while not computing.is_set():  # the 11 are out of the queue, in one batch
                await asyncio.sleep(0.01)
            late = [asyncio.ensure_future(batcher.submit({"x": i}, None, timeout_s=60)) for i in range(3)]
            await asyncio.sleep(0.01)
            during = (gauge(), batcher.queued)
            release.set()
            await asyncio.gather(*first, *late)
            return during, gauge()
        finally:
            await batcher.close()

    (during, queued), after = asyncio.run(main())
    assert during == queued == 3
    assert after == 0


def test_the_queued_gauge_is_0_on_an_idle_server(keyed_server, make_libero_observation):
    def client(i: int) -> None:
        with WebsocketPolicy("127.0.0.1", keyed_server.port, api_key=KEY, recv_timeout_s=120) as policy:
            policy.infer(make_libero_observation(i))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(11)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert keyed_server.metric("cofact_queued_requests", AUTH) == 0
    assert '"queued":0' in keyed_server.get("/readyz")[1].replace(" ", "")


# ------------------------------------------------------------------ items: empty api keys, zero-byte limits


@pytest.mark.parametrize(("argv", "env", "message"), [
    (["--api-key", ""], None, "the api key (--api-key or $COFACT_API_KEY) is empty"),
    ([], "", "the api key (--api-key or $COFACT_API_KEY) is empty"),
    (["--max-message-mb", "1e-300"], None, "--max-message-mb: must be at least 1024 bytes"),
    (["--max-inflight-mb", "1e-300"], None, "--max-inflight-mb: must be at least 1024 bytes"),
    (["--max-message-mb", "0.0009"], None, "--max-message-mb: must be at least 1024 bytes"),
], ids=["--api-key ''", "COFACT_API_KEY=", "--max-message-mb 1e-300", "--max-inflight-mb 1e-300",
        "--max-message-mb 0.0009"])
def test_settings_that_would_disable_auth_or_refuse_everything_are_one_line_and_exit_2(argv, env, message,
                                                                                     monkeypatch, capsys):
    """Refused with the settings' other checks, before anything is loaded (with --check, which would otherwise
    report the checkpoint usable and exit 0)."""
    from cofact_server.serving import cli

    if env is not None:
        monkeypatch.setenv("COFACT_API_KEY", env)
    else:
        monkeypatch.delenv("COFACT_API_KEY", raising=False)
    with pytest.raises(SystemExit) as done:
        cli.main([*argv, "--device", "cpu", "--check", "--port", "0", "--grpc-port", "-1"])
    err = capsys.readouterr().err
    assert done.value.code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def test_a_key_given_with_the_environment_empty_is_used(monkeypatch, capsys):
    from cofact_server.serving import cli

    monkeypatch.setenv("COFACT_API_KEY", "")
    with pytest.raises(SystemExit) as done:
        cli.main(["--api-key", "k", "--device", "cpu", "--check", "--port", "0", "--grpc-port", "-1"])
    assert done.value.code == 0, capsys.readouterr().err
