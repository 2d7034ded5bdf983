"""Real-time chunking on lerobot's RTCProcessor: the per-request inputs, their normalisation, and the
mixed-batch adapter against lerobot's own call for each request alone."""

import numpy as np
import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor

from cofact_server.model.params import CofactParams, InvalidParams
from cofact_server.model.rtc import ActionNormalizer, InvalidRTC, RTCInputs, RTCPlanner


@pytest.fixture(scope="module")
def reach_loaded():
    from cofact_server.model.checkpoint import load_policy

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
    return RTCInputs(np.random.default_rng(seed).normal(0, 0.02, (n, dim)).astype(np.float32), delay, horizon)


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
        RTCInputs(**values).check(action_dim=2, chunk_size=10)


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
