"""CofactPI05 against lerobot's own PI05Pytorch on the bundled tiny checkpoint (real model class)."""

import numpy as np
import pytest
import torch

from cofact_server.model import CofactPI05
from cofact_server.params import CofactParams, InvalidParams


def p(mode="opg", gamma=2.0, beta=0.15, seed=1):
    return CofactParams(mode=mode, gamma=gamma, beta=beta, seed=seed)


@pytest.fixture
def batch2(tiny_engine, make_observations):
    return tiny_engine.prepare(make_observations(tiny_engine, 2, seed=3))


@pytest.mark.parametrize("attention, tolerance", [("eager", 0.0), ("sdpa", 1e-5)])
def test_mode_none_equals_stock_pi05(tiny_engine, batch2, attention, tolerance):
    params = [p("none", 0.0, 0.0, seed=5), p("none", 0.0, 0.0, seed=6)]
    noise = tiny_engine.noise_for(params)
    stock = tiny_engine.model.sample_actions(batch2.images, batch2.image_masks, batch2.tokens, batch2.token_masks,
                                             noise=noise)
    engine = CofactPI05(tiny_engine.loaded, prefix_attention=attention)
    ours = engine.sample_actions(batch2, params)
    assert (stock - ours).abs().max() <= tolerance  # eager is lerobot's own path: bit-identical


def test_counterfactual_rows_equal_stock_run_with_task_masked(tiny_engine, batch2):
    # cfg with gamma 0 returns v_uncond: the counterfactual trajectory alone
    params = [p("cfg", 0.0, 0.0, seed=5), p("cfg", 0.0, 0.0, seed=6)]
    noise = tiny_engine.noise_for(params)
    masked = batch2.token_masks & ~batch2.task_masks
    assert masked.sum() < batch2.token_masks.sum() and masked.sum() > 0
    stock = tiny_engine.model.sample_actions(batch2.images, batch2.image_masks, batch2.tokens, masked, noise=noise)
    ours = tiny_engine.sample_actions(batch2, params)
    torch.testing.assert_close(ours, stock, atol=1e-5, rtol=1e-5)
    factual = tiny_engine.sample_actions(batch2, [p("none", 0, 0, 5), p("none", 0, 0, 6)])
    assert (factual - ours).abs().max() > 1e-4  # the task does change the actions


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


def test_beta_zero_leaves_the_kv_cache_untouched(tiny_engine, batch2):
    eng = tiny_engine
    params = [p("opg", 2.0, 0.0), p("opg", 2.0, 0.5)]
    pad, cache = eng._prefix(batch2, [0, 1])
    before = [(layer.keys.clone(), layer.values.clone()) for layer in cache.layers]
    eng._apply_ccr(cache, pad, 2, [0, 1], [1], params)
    for li, (layer, (k, v)) in enumerate(zip(cache.layers, before)):
        # row 0: factual, beta 0; rows 2, 3: counterfactual rows; all untouched
        for row in (0, 2, 3):
            assert torch.equal(layer.keys[row], k[row]) and torch.equal(layer.values[row], v[row])
        changed = not torch.equal(layer.keys[1], k[1])
        assert changed == (li in eng.ccr.layers)


def test_ccr_changes_actions_and_mode_none_with_ccr_differs_from_plain(tiny_engine, batch2):
    plain = tiny_engine.sample_actions(batch2, [p("none", 0, 0.0, 5), p("none", 0, 0.0, 6)])
    cleaned = tiny_engine.sample_actions(batch2, [p("none", 0, 0.5, 5), p("none", 0, 0.5, 6)])
    assert (plain - cleaned).abs().max() > 1e-5


def test_mixed_batch_gives_each_request_its_result_alone(tiny_engine, make_observations):
    obs = make_observations(tiny_engine, 8, seed=11)
    params = [p("none", 0.0, 0.0, 1), p("opg", 2.0, 0.15, 2), p("cfg", 1.5, 0.0, 3), p("add", 0.5, 0.1, 4),
              p("sub", 0.7, 0.0, 5), p("opg", 3.0, 0.0, 6), p("none", 0.0, 0.2, 7), p("opg", 1.0, 1.0, 8)]
    together = tiny_engine.sample_actions(tiny_engine.prepare(obs), params)
    for i in range(8):
        alone = tiny_engine.sample_actions(tiny_engine.prepare(obs[i:i + 1]), params[i:i + 1])
        torch.testing.assert_close(together[i:i + 1], alone, atol=1e-5, rtol=1e-5)


def test_seeded_noise_is_per_request(tiny_engine, make_observations):
    obs = make_observations(tiny_engine, 2, seed=4)
    a = tiny_engine.predict(obs, [p(seed=9), p(seed=10)])
    b = tiny_engine.predict(obs[::-1], [p(seed=10), p(seed=9)])
    np.testing.assert_allclose(a[::-1], b, atol=1e-5)
    c = tiny_engine.predict(obs, [p(seed=11), p(seed=10)])
    assert np.abs(a[0] - c[0]).max() > 1e-3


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
