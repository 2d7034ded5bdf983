"""CofactPI05 against lerobot's own PI05Pytorch on the bundled tiny checkpoint (real model class)."""

import numpy as np
import pytest
import torch

from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.engine.reference import reference_sample_actions
from cofact_server.model.params import CofactParams, InvalidParams


def p(mode="opg", gamma=2.0, beta=0.15, seed=1):
    return CofactParams(mode=mode, gamma=gamma, beta=beta, seed=seed)


@pytest.fixture
def batch2(tiny_engine, make_observations):
    return tiny_engine.prepare(make_observations(tiny_engine, 2, seed=3))


@pytest.mark.parametrize("attention", ["eager", "sdpa"])
def test_mode_none_equals_stock_pi05(tiny_engine, batch2, attention):
    params = [p("none", 0.0, 0.0, seed=5), p("none", 0.0, 0.0, seed=6)]
    noise = tiny_engine.noise_for(params)
    stock = tiny_engine.model.sample_actions(batch2.images, batch2.image_masks, batch2.tokens, batch2.token_masks,
                                             noise=noise)
    engine = CofactPI05(tiny_engine.loaded, EngineOptions(attention=attention))
    if attention == "eager":  # the reference path is lerobot's own sampling: bit-identical
        assert torch.equal(reference_sample_actions(engine, batch2, params), stock)
    torch.testing.assert_close(engine.sample_actions(batch2, params), stock, atol=1e-5, rtol=1e-5)


def test_counterfactual_rows_equal_stock_run_with_task_masked(tiny_engine, batch2):
    # cfg with gamma 0 returns v_uncond on the real action dims (padded dims keep v_cond's): over one Euler step
    # from the same noise, the real dims are stock pi0.5's on the task-masked prompt, the padded ones the factual's
    eng, d = tiny_engine, tiny_engine.action_dim
    params = [p("cfg", 0.0, 0.0, seed=5), p("cfg", 0.0, 0.0, seed=6)]
    noise = eng.noise_for(params)
    masked = batch2.token_masks & ~batch2.task_masks
    assert masked.sum() < batch2.token_masks.sum() and masked.sum() > 0

    def stock(token_masks):
        return eng.model.sample_actions(batch2.images, batch2.image_masks, batch2.tokens, token_masks, noise=noise,
                                        num_steps=1)

    saved, eng.config.num_inference_steps = eng.config.num_inference_steps, 1
    try:
        ours = eng.sample_actions(batch2, params)
    finally:
        eng.config.num_inference_steps = saved
    cf, factual = stock(masked), stock(batch2.token_masks)
    torch.testing.assert_close(ours[..., :d], cf[..., :d], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(ours[..., d:], factual[..., d:], atol=1e-5, rtol=1e-5)
    assert (factual - cf)[..., :d].abs().max() > 1e-4  # the task does change the actions


def test_task_mask_covers_the_task_words_and_keeps_the_state(tiny_engine, batch2):
    tok = tiny_engine.loaded.tokenizer
    words = tok.convert_ids_to_tokens(batch2.tokens[0][batch2.task_masks[0]].tolist())
    assert " ".join(words) == "put the red cube on the plate"
    kept = tok.convert_ids_to_tokens(batch2.tokens[0][batch2.token_masks[0] & ~batch2.task_masks[0]].tolist())
    assert kept[:3] == ["<bos>", "task", ":"] and "state" in kept and kept[-2:] == ["action", ":"]


def test_gamma_zero_and_cfg_gamma_one_give_the_factual_result(tiny_engine, batch2):
    factual = tiny_engine.sample_actions(batch2, [p("none", 0, 0, 5), p("none", 0, 0, 6)])
    for mode, gamma in (("opg", 0.0), ("add", 0.0), ("sub", 0.0), ("cfg", 1.0)):
        out = tiny_engine.sample_actions(batch2, [p(mode, gamma, 0.0, 5), p(mode, gamma, 0.0, 6)])
        torch.testing.assert_close(out, factual, atol=1e-5, rtol=1e-5)
    guided = tiny_engine.sample_actions(batch2, [p("opg", 2.0, 0.0, 5), p("opg", 2.0, 0.0, 6)])
    assert (guided - factual).abs().max() > 1e-5


def engine_with(tiny_engine, **ccr):
    """The tiny engine with other CCR settings (the same loaded weights)."""
    return CofactPI05(tiny_engine.loaded, ccr_settings=tiny_engine.ccr.overridden(**ccr))


def kv(cache):
    return [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]


def rows_equal(a, b, row):
    return all(torch.equal(ka[row], kb[row]) and torch.equal(va[row], vb[row]) for (ka, va), (kb, vb) in zip(a, b))


@pytest.mark.parametrize("placement", ["forward", "cache"])
def test_beta_zero_leaves_the_kv_cache_untouched(tiny_engine, batch2, placement):
    eng = engine_with(tiny_engine, layers=(1, 3), placement=placement)
    params = [p("opg", 2.0, 0.0), p("opg", 2.0, 0.5)]
    plain = kv(eng._prefix(batch2, [0, 1])[1])
    cleaned = kv(eng._prefix(batch2, [0, 1], eng._ccr_request(2, [0, 1], params))[1])
    # row 0: factual, beta 0; rows 2, 3: counterfactual rows; all untouched
    for row in (0, 2, 3):
        assert rows_equal(cleaned, plain, row)
    # row 1 (beta 0.5) changes from its first CCR layer on; below it nothing does
    changed = [not rows_equal(cleaned[li:li + 1], plain[li:li + 1], 1) for li in range(eng.depth)]
    assert changed == ([False, True, True, True] if placement == "forward" else [False, True, False, True])


@pytest.mark.parametrize("placement", ["forward", "cache"])
def test_beta_zero_for_every_row_equals_no_ccr(tiny_engine, batch2, placement):
    eng = engine_with(tiny_engine, layers=(1, 3), placement=placement)
    request = eng._ccr_request(2, [0, 1], [p(beta=0.5), p(beta=0.5)])
    request.beta = torch.zeros(2)
    assert rows_equal(kv(eng._prefix(batch2, [0, 1], request)[1]), kv(eng._prefix(batch2, [0, 1])[1]), slice(None))
    alone = eng.sample_actions(batch2, [p("opg", 2.0, 0.0, 5), p("none", 0.0, 0.0, 6)])
    mixed = eng.sample_actions(batch2, [p("opg", 2.0, 0.0, 5), p("none", 0.0, 0.3, 6)])
    assert torch.equal(mixed[0], alone[0]) and not torch.equal(mixed[1], alone[1])


def test_forward_placement_equals_cache_placement_with_only_the_last_layer(tiny_engine, batch2):
    params = [p("opg", 2.0, 0.5, 5), p("none", 0.0, 1.0, 6)]
    last = (tiny_engine.depth - 1,)
    fwd, cache = (engine_with(tiny_engine, layers=last, placement=pl) for pl in ("forward", "cache"))
    request = fwd._ccr_request(2, [0, 1], params)
    assert rows_equal(kv(fwd._prefix(batch2, [0, 1], request)[1]), kv(cache._prefix(batch2, [0, 1], request)[1]),
                      slice(None))
    assert torch.equal(fwd.sample_actions(batch2, params), cache.sample_actions(batch2, params))
    # an earlier layer changes what the later ones compute, so there the placements differ
    fwd, cache = (engine_with(tiny_engine, layers=(1, 3), placement=pl) for pl in ("forward", "cache"))
    assert (fwd.sample_actions(batch2, params) - cache.sample_actions(batch2, params)).abs().max() > 1e-6


@pytest.mark.parametrize("placement", ["forward", "cache"])
def test_counterfactual_rows_are_those_of_a_run_without_ccr(tiny_engine, batch2, placement):
    eng = engine_with(tiny_engine, layers=(1, 2), placement=placement)
    plain = kv(eng._prefix(batch2, [0, 1])[1])
    cleaned = kv(eng._prefix(batch2, [0, 1], eng._ccr_request(2, [0, 1], [p(beta=1.0), p(beta=0.5)]))[1])
    assert rows_equal(cleaned, plain, slice(2, 4))
    assert not rows_equal(cleaned, plain, 0)


def test_ccr_changes_actions_and_mode_none_with_ccr_differs_from_plain(tiny_engine, batch2):
    plain = tiny_engine.sample_actions(batch2, [p("none", 0, 0.0, 5), p("none", 0, 0.0, 6)])
    cleaned = tiny_engine.sample_actions(batch2, [p("none", 0, 0.5, 5), p("none", 0, 0.5, 6)])
    assert (plain - cleaned).abs().max() > 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("placement, layers", [("forward", None), ("forward", (1, 3)), ("cache", (1, 3))])
def test_mixed_batch_gives_each_request_its_result_alone(tiny_engine, make_observations, placement, layers):
    eng = engine_with(tiny_engine, placement=placement, layers=layers)
    obs = make_observations(tiny_engine, 8, seed=11)
    params = [p("none", 0.0, 0.0, 1), p("opg", 2.0, 0.15, 2), p("cfg", 1.5, 0.0, 3), p("add", 0.5, 0.1, 4),
              p("sub", 0.7, 0.0, 5), p("opg", 3.0, 0.0, 6), p("none", 0.0, 0.2, 7), p("opg", 1.0, 1.0, 8)]
    together = eng.sample_actions(eng.prepare(obs), params)
    for i in range(8):
        alone = eng.sample_actions(eng.prepare(obs[i:i + 1]), params[i:i + 1])
        torch.testing.assert_close(together[i:i + 1], alone, atol=1e-5, rtol=1e-5)


def test_seeded_noise_is_per_request(tiny_engine, make_observations):
    obs = make_observations(tiny_engine, 2, seed=4)
    a = tiny_engine.predict(obs, [p(seed=9), p(seed=10)])
    b = tiny_engine.predict(obs[::-1], [p(seed=10), p(seed=9)])
    np.testing.assert_allclose(a[::-1], b, atol=1e-5)
    c = tiny_engine.predict(obs, [p(seed=11), p(seed=10)])
    assert np.abs(a[0] - c[0]).max() > 1e-3


def test_noise_scale_scales_each_requests_noise_and_zero_makes_sampling_deterministic(tiny_engine, make_observations):
    params = [p("none", 0.0, 0.0, seed=9), p("none", 0.0, 0.0, seed=10)]
    half = CofactPI05(tiny_engine.loaded, EngineOptions(noise_scale=0.5))
    torch.testing.assert_close(half.noise_for(params), 0.5 * tiny_engine.noise_for(params))
    zero = CofactPI05(tiny_engine.loaded, EngineOptions(noise_scale=0.0))
    obs = make_observations(tiny_engine, 1, seed=4) * 2  # the same observation twice, under two seeds
    chunks = zero.predict(obs, params)
    np.testing.assert_array_equal(chunks[0], chunks[1])  # no noise left for the seeds to differ by
    sampled = tiny_engine.predict(obs, params)
    assert np.abs(sampled[0] - sampled[1]).max() > 1e-3


@pytest.mark.parametrize("scale", [-0.1, 4.5, float("nan"), True])
def test_noise_scale_out_of_range_is_refused_naming_the_flag(scale):
    from cofact_server.model.engine.options import EngineOptionError

    with pytest.raises(EngineOptionError, match="--noise-scale"):
        EngineOptions(noise_scale=scale)


def test_noise_scale_out_of_range_is_refused_at_the_command_line(capsys):
    from cofact_server.serving import cli

    with pytest.raises(SystemExit) as exited:
        cli.main(["--noise-scale", "5", "--device", "cpu"])
    err = capsys.readouterr().err.strip()
    assert exited.value.code == 2 and "\n" not in err
    assert err.startswith("cofact-serve: argument --noise-scale: must be in [0, 4], got 5")


def test_predict_returns_unnormalised_chunks_of_the_real_action_dim(tiny_engine, make_observations):
    out = tiny_engine.predict(make_observations(tiny_engine, 3), [p()] * 3)
    assert out.shape == (3, tiny_engine.config.chunk_size, 7) and out.dtype == np.float32
    assert np.isfinite(out).all()


@pytest.mark.parametrize("bad, field", [({"mode": "magic"}, "cofact.mode"), ({"gamma": -1.0}, "cofact.gamma"),
                                        ({"beta": 1.5}, "cofact.beta"), ({"gamma": float("nan")}, "cofact.gamma"),
                                        ({"seed": -3}, "cofact.seed"), ({"colour": 1}, "unknown field")])
def test_invalid_params_name_the_field(bad, field):
    with pytest.raises(InvalidParams, match=field):
        CofactParams().updated(bad)


def test_server_ccr_flags_override_the_checkpoint_and_the_metadata_reports_them(tiny_engine):
    from cofact_server.serving.cli import parser
    from cofact_server.serving.config import CCROverrides, ServeConfig, from_args
    from cofact_server.serving.plan import PlanError, resolve_plan
    from cofact_server.serving.worker import build_worker

    cfg = from_args(parser().parse_args(["--ccr-placement", "cache", "--ccr-eps-mode", "absolute", "--ccr-eps", "0.5",
                                         "--ccr-top-k", "2", "--ccr-layers", "2,1"]))
    worker = build_worker(*resolve_plan(cfg))
    assert worker.metadata().ccr == {"layers": [1, 2], "placement": "cache", "top_k": 2, "eps": 0.5,
                                        "eps_mode": "absolute", "solver": "eigh"}
    with pytest.raises(PlanError, match=r"--ccr-layers: CCR layers \[7\] do not exist in a 4-layer backbone"):
        resolve_plan(ServeConfig(ccr=CCROverrides(layers=(3, 7))))  # before anything is loaded
    # unset flags keep the checkpoint's settings: the paper's placement and the relative threshold
    assert build_worker(*resolve_plan(ServeConfig())).metadata().ccr == tiny_engine.ccr.describe()
    assert (tiny_engine.ccr.placement, tiny_engine.ccr.eps_mode) == ("forward", "relative")


@pytest.mark.parametrize("flag, value", [("--ccr-placement", "sideways"), ("--ccr-eps-mode", "percent"),
                                         ("--ccr-top-k", "0"), ("--ccr-eps", "-1"), ("--ccr-solver", "lanczos"),
                                         ("--ccr-layers", "2,x")])
def test_bad_ccr_flags_exit_2_naming_the_flag(flag, value, capsys):
    from cofact_server.serving.cli import parser

    with pytest.raises(SystemExit) as exited:
        parser().parse_args([flag, value])
    assert exited.value.code == 2 and flag in capsys.readouterr().err.splitlines()[-1]
