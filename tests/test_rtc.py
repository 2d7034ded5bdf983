"""Real-time chunking on lerobot's RTCProcessor: the per-request inputs, their normalisation, and the
mixed-batch adapter against lerobot's own call for each request alone."""

import numpy as np
import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from cofact_client.rtc_inputs import InvalidRTC, RtcInputs
from cofact_server.model.engine.rtc import ActionNormalizer, RTCPlanner
from cofact_server.model.params import CofactParams, InvalidParams


@pytest.fixture(scope="module")
def reach_loaded():
    from cofact_server.model.checkpoints.loading import load_policy

    return load_policy("reach")


def test_normalise_then_unnormalise_is_the_identity(reach_loaded):
    norm = ActionNormalizer(reach_loaded.postprocessor, torch.device("cpu"))
    actions = torch.tensor(np.random.default_rng(0).uniform(-0.05, 0.05, (1, 6, 2)), dtype=torch.float32)
    normalised = norm(actions)
    assert not torch.allclose(normalised, actions)  # the statistics do something
    torch.testing.assert_close(reach_loaded.postprocessor(normalised), actions, atol=1e-6, rtol=1e-5)
    model_space = torch.randn(1, 10, 2)
    torch.testing.assert_close(norm(reach_loaded.postprocessor(model_space)), model_space, atol=1e-5, rtol=1e-5)


def _inputs(n=6, delay=2, horizon=5, dim=2, seed=0):
    return RtcInputs(np.random.default_rng(seed).normal(0, 0.02, (n, dim)).astype(np.float32), delay, horizon)


@pytest.mark.parametrize("change, field", [
    (dict(prefix_actions=np.zeros((6, 3), np.float32)), "prefix_actions: expected \\[n, 2\\]"),
    (dict(prefix_actions=np.zeros((11, 2), np.float32)), "prefix_actions: expected \\[n, 2\\] with 1 <= n <= 10"),
    (dict(prefix_actions=np.full((6, 2), np.nan, np.float32)), "prefix_actions: contains NaN"),
    (dict(delay=6, horizon=5), "delay: 6 is outside \\[0, horizon = 5\\]"),
    (dict(delay=10, horizon=10), "delay: 10 steps is not shorter than this checkpoint's chunk of 10"),
    (dict(horizon=0), "horizon: 0 is outside \\[1, 10\\]"),
    (dict(prefix_actions=np.zeros((1, 2), np.float32), delay=2), "delay: 2 steps but only 1 prefix actions"),
])
def test_inputs_that_do_not_fit_name_the_field(change, field):
    base = _inputs()
    values = {"prefix_actions": base.prefix_actions, "delay": base.delay, "horizon": base.horizon, **change}
    with pytest.raises(InvalidRTC, match=f"cofact.rtc.{field}"):
        RtcInputs(**values).check(action_dim=2, chunk_size=10)


@pytest.mark.parametrize("wire, message", [
    ([1, 2], "cofact.rtc: expected a map"),
    ({"prefix_actions": [[0, 0]], "delay": 1}, "missing horizon"),
    ({"prefix_actions": [[0, 0]], "delay": 1, "horizon": 2, "lag": 3}, "unknown lag"),
    ({"prefix_actions": [[0, 0]], "delay": 1.5, "horizon": 2}, "cofact.rtc.delay: expected a whole number"),
    ({"prefix_actions": [["a", 0]], "delay": 1, "horizon": 2}, "cofact.rtc.prefix_actions: expected an"),
])
def test_the_wire_map_is_checked_field_by_field(wire, message):
    with pytest.raises(InvalidParams, match=message):
        CofactParams().updated({"rtc": wire})


def test_params_carry_rtc_without_changing_what_they_compare():
    p = CofactParams().updated({"rtc": {"prefix_actions": [[0.1, 0.2]], "delay": 1, "horizon": 1}})
    assert p.rtc.prefix_actions.dtype == np.float32 and p.rtc.prefix_actions.shape == (1, 2)
    assert p == CofactParams() and p.rtc.describe() == {"prefix_len": 1, "delay": 1, "horizon": 1}


def test_the_mixed_batch_adapter_gives_each_row_what_lerobot_gives_it_alone(reach_loaded):
    """Rows with different delays, horizons and prefix lengths, and rows without RTC, in one batch."""
    planner = RTCPlanner(reach_loaded.postprocessor, action_dim=2, chunk_size=10, device=torch.device("cpu"))
    rtc = [_inputs(6, 2, 5, seed=1), None, _inputs(4, 1, 8, seed=2), _inputs(8, 2, 5, seed=3), None,
           _inputs(10, 0, 10, seed=4)]
    guide = planner.plan(rtc)
    assert len(guide.groups) == 3  # (2, 5) shared by rows 0 and 3; row 2 (horizon 8 clamped to its 4 actions); row 5
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(8, 10, 32, generator=gen)  # two extra rows stand for counterfactual/padding rows
    v = torch.randn(8, 10, 32, generator=gen)
    alone = RTCProcessor(RTCConfig())
    for time in (1.0, 0.6, 0.1):
        out = guide(x, v, time)
        for row, r in enumerate(rtc + [None, None]):
            if r is None:
                assert torch.equal(out[row], v[row])  # untouched, bit for bit
                continue
            # as lerobot's pi0.5 passes it: the normalised leftover [1, n, action_dim], padded inside denoise_step
            prefix = planner.normalizer(torch.tensor(r.prefix_actions)[None])
            expected = alone.denoise_step(x[row:row + 1], prefix, r.delay, time, lambda _x, row=row: v[row:row + 1],
                                          execution_horizon=r.horizon)
            torch.testing.assert_close(out[row, :, :2], expected[0, :, :2], atol=1e-6, rtol=1e-5)
            assert torch.equal(out[row, :, 2:], v[row, :, 2:])  # padded dims keep the velocity
            assert not torch.allclose(out[row, :, :2], v[row, :, :2])  # and the guidance did act
    assert planner.plan([None, None]) is None  # a batch without RTC does no RTC work


def test_the_pull_is_toward_the_prefix(reach_loaded):
    """One Euler step's predicted clean actions move toward the prefix on the delayed steps."""
    planner = RTCPlanner(reach_loaded.postprocessor, action_dim=2, chunk_size=10, device=torch.device("cpu"))
    r = _inputs(6, 3, 6, seed=5)
    guide = planner.plan([r])
    x, v = torch.randn(1, 10, 32), torch.randn(1, 10, 32)
    target = guide.groups[0].prefix[0, :3]
    time = 0.5
    before = (x - time * v)[0, :3, :2]
    after = (x - time * guide(x, v, time))[0, :3, :2]
    assert (after - target).norm() < (before - target).norm()


def _engine_obs(to_engine_observation, make_libero_observation, seed):
    return to_engine_observation(make_libero_observation(seed=seed))


def test_a_mixed_batch_gives_each_request_what_it_gets_alone(tiny_engine, make_libero_observation,
                                                             to_engine_observation):
    rng = np.random.default_rng(3)
    prev = [rng.normal(0, 0.5, (n, 7)).astype(np.float32) for n in (8, 6, 10)]
    params = [CofactParams(mode="opg", gamma=2.0, beta=0.15, seed=1, rtc=RtcInputs(prev[0], 2, 6)),
              CofactParams(mode="none", gamma=0.0, beta=0.0, seed=2),
              CofactParams(mode="cfg", gamma=1.5, beta=0.0, seed=3, rtc=RtcInputs(prev[1], 3, 5)),
              CofactParams(mode="opg", gamma=2.0, beta=0.15, seed=4),
              CofactParams(mode="none", gamma=0.0, beta=0.0, seed=5, rtc=RtcInputs(prev[2], 1, 8))]
    obs = [_engine_obs(to_engine_observation, make_libero_observation, i) for i in range(len(params))]
    together = tiny_engine.predict(obs, params)
    for i, p in enumerate(params):
        alone = tiny_engine.predict([obs[i]], [p])[0]
        np.testing.assert_allclose(together[i], alone, atol=1e-5, rtol=1e-5)
    # RTC changed the requests that asked for it, and nothing else
    plain = tiny_engine.predict(obs, [CofactParams(p.mode, p.gamma, p.beta, p.seed) for p in params])
    for i, p in enumerate(params):
        assert (p.rtc is None) == np.array_equal(together[i], plain[i])


def test_the_new_chunk_starts_where_the_old_one_leaves_off(tiny_engine, make_libero_observation,
                                                           to_engine_observation):
    """The seam: the new chunk's actions over the delay follow the previous chunk's, in the robot's units."""
    obs = [_engine_obs(to_engine_observation, make_libero_observation, 7)]
    for mode, beta in (("none", 0.0), ("opg", 0.15)):
        free = tiny_engine.predict(obs, [CofactParams(mode=mode, gamma=2.0, beta=beta, seed=0)])[0]
        prev = free[::-1].copy()  # a previous chunk unlike what the model would do now
        guided = tiny_engine.predict(obs, [CofactParams(mode=mode, gamma=2.0, beta=beta, seed=0,
                                                        rtc=RtcInputs(prev, 3, 6))])[0]
        d = 3
        gap_free = np.abs(free[:d] - prev[:d]).mean()
        gap_rtc = np.abs(guided[:d] - prev[:d]).mean()
        assert gap_rtc < 0.25 * gap_free, (mode, gap_rtc, gap_free)


def test_rtc_over_the_wire_and_bad_inputs_answered_to_that_caller_only(server, make_libero_observation):
    from cofact_client import InvalidRequestError
    from cofact_client.websocket_policy import WebsocketPolicy

    prev = np.random.default_rng(0).normal(0, 0.3, (7, 7)).astype(np.float32)
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        obs = make_libero_observation(seed=2)
        plain = client.infer(obs, mode="none", beta=0.0, seed=9)
        reply = client.infer(obs, mode="none", beta=0.0, seed=9, rtc={"prefix_actions": prev, "delay": 2, "horizon": 5})
        assert reply["cofact"]["rtc"] == {"prefix_len": 7, "delay": 2, "horizon": 5}
        assert reply["actions"].shape == (10, 7) and not np.allclose(reply["actions"], plain["actions"])
        bad = [({"prefix_actions": prev[:, :3], "delay": 2, "horizon": 5},
                "cofact.rtc.prefix_actions: expected \\[n, 7\\]"),
               ({"prefix_actions": np.full((7, 7), np.nan, np.float32), "delay": 2, "horizon": 5}, "contains NaN"),
               ({"prefix_actions": prev, "delay": 6, "horizon": 5}, "cofact.rtc.delay: 6 is outside"),
               ({"prefix_actions": prev, "delay": 12, "horizon": 10}, "not shorter than this checkpoint's chunk of 10")]
        for rtc, message in bad:
            with pytest.raises(InvalidRequestError, match=message):
                client.infer(obs, rtc=rtc)
        again = client.infer(obs, mode="none", beta=0.0, seed=9, rtc={"prefix_actions": prev, "delay": 2, "horizon": 5})
        np.testing.assert_array_equal(again["actions"], reply["actions"])  # the same session, the same answer


def test_rtc_over_grpc_is_the_same_request(server, make_libero_observation):
    import grpc

    from cofact.v1 import policy_pb2, policy_pb2_grpc
    from cofact_client.tensors import from_proto, to_proto
    from cofact_client.websocket_policy import WebsocketPolicy

    prev = np.random.default_rng(1).normal(0, 0.3, (5, 7)).astype(np.float32)
    obs = make_libero_observation(seed=4)
    with WebsocketPolicy("127.0.0.1", server.port) as client:
        ws = client.infer(obs, mode="opg", seed=3, rtc={"prefix_actions": prev, "delay": 1, "horizon": 4})["actions"]
    arrays = {k: to_proto(np.asarray(v)) for k, v in obs.items() if k != "prompt"}
    request = policy_pb2.InferRequest(observation=arrays, prompt=obs["prompt"], cofact=policy_pb2.CofactParams(
        mode="opg", seed=3, rtc=policy_pb2.RTCInputs(prefix_actions=to_proto(prev), delay=1, horizon=4)))
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as channel:
        stub = policy_pb2_grpc.PolicyStub(channel)
        np.testing.assert_allclose(from_proto(stub.Infer(request, timeout=60).actions), ws, atol=1e-6)
        request.cofact.rtc.delay = 9
        with pytest.raises(grpc.RpcError) as err:
            stub.Infer(request, timeout=60)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "cofact.rtc.delay" in err.value.details()


def test_rtc_order_matters_only_for_guided_requests(tiny_engine, make_libero_observation, to_engine_observation):
    import dataclasses

    from cofact_server.model.engine.cofact_pi05 import CofactPI05

    before = CofactPI05(tiny_engine.loaded, dataclasses.replace(tiny_engine.options, rtc_order="before-guidance"),
                        ccr_settings=tiny_engine.ccr)
    obs = [_engine_obs(to_engine_observation, make_libero_observation, 11)]
    prev = np.random.default_rng(2).normal(0, 0.5, (8, 7)).astype(np.float32)
    for mode, beta, same in (("none", 0.0, True), ("opg", 0.15, False)):
        p = [CofactParams(mode=mode, gamma=2.0, beta=beta, seed=3, rtc=RtcInputs(prev, 2, 6))]
        a, b = tiny_engine.predict(obs, p), before.predict(obs, p)
        assert np.allclose(a, b, atol=1e-6) == same, mode
