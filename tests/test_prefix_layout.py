"""The compact prefix layout (model/engine/prefix_layout.py: no empty cameras, prompts cut to the batch's bucket) against
lerobot's layout (every camera, prompts padded to tokenizer_max_length), on the tiny checkpoint."""

import pytest
import torch

from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.engine.prefix_layout import PROMPT_BUCKET, prompt_buckets, prompt_length_bucket, trim_prompts
from cofact_server.model.params import CofactParams

MIXED = [("none", 0.0, 0.0), ("opg", 2.0, 0.15), ("cfg", 1.5, 0.0), ("add", 0.5, 0.1), ("sub", 0.7, 0.0),
         ("opg", 3.0, 0.0), ("none", 0.0, 0.2), ("opg", 1.0, 1.0)]
SHORT, MEDIUM = "pick the cube", "move the tennis ball from the yellow plate to the blue plate"  # 2 buckets of 16
LONG = "move the tennis ball from the yellow plate to the blue plate and then close the drawer"
WRIST = "observation.images.wrist_image"


def params_of(rows, seed=0):
    return [CofactParams(mode, gamma, beta, seed=seed + i) for i, (mode, gamma, beta) in enumerate(rows)]


@pytest.fixture(scope="module")
def layouts(tiny_engine):
    """(compact, lerobot-layout) engine builders on the tiny checkpoint's weights, per CCR placement."""
    made = {}

    def make(placement="forward", compact=True):
        key = (placement, compact)
        if key not in made:
            ccr = tiny_engine.ccr.overridden(placement=placement, layers=(1, 3))
            made[key] = CofactPI05(tiny_engine.loaded, EngineOptions(), ccr_settings=ccr, compact_prefix=compact)
        return made[key]
    return make


def observations_of(engine, make_observations, b, seed, empty_camera, prompts=None):
    obs = make_observations(engine, b, seed=seed)
    if prompts:
        obs = [{**o, "task": prompts[i % len(prompts)]} for i, o in enumerate(obs)]
    if empty_camera:
        obs = [{k: v for k, v in o.items() if k != WRIST} for o in obs]
    return obs


def test_prompt_buckets():
    assert [prompt_length_bucket(n, 48) for n in (0, 1, 16, 17, 33, 48, 60)] == [16, 16, 16, 32, 48, 48, 48]
    assert [prompt_length_bucket(n, 200) for n in (33, 64, 65, 129, 190)] == [64, 64, 128, 200, 200]
    assert prompt_buckets(200) == (16, 32, 64, 128, 200) and prompt_buckets(48) == (16, 32, 48)
    assert {prompt_length_bucket(n, 200) for n in range(300)} == set(prompt_buckets(200))
    masks = torch.tensor([[True] * 3 + [False] * 45, [True] * 20 + [False] * 28])
    cut, ids = trim_prompts(48, masks, torch.arange(96).view(2, 48))
    assert cut.shape == ids.shape == (2, 32) and torch.equal(ids, torch.arange(96).view(2, 48)[:, :32])
    with pytest.raises(ValueError, match="right-padded"):
        trim_prompts(48, masks.flip(1))


@pytest.mark.parametrize("empty_camera", [pytest.param(False, marks=pytest.mark.slow), True])
def test_the_prefix_keeps_every_real_token_and_position(layouts, make_observations, empty_camera):
    """Same real tokens per row (factual and task-masked counterfactual), same K/V at them, at every layer."""
    compact, full = layouts(compact=True), layouts(compact=False)
    obs = observations_of(compact, make_observations, 3, 4, empty_camera, prompts=[SHORT, MEDIUM, SHORT])
    cf_of = [0, 2]
    small, big = compact.prepare(obs), full.prepare(obs)
    with torch.no_grad():
        (pad_c, cache_c), (pad_f, cache_f) = compact._prefix(small, cf_of), full._prefix(big, cf_of)  # noqa: SLF001
    assert len(small.images) == (1 if empty_camera else 2) and len(big.images) == 2
    assert pad_c.shape[1] < pad_f.shape[1] and pad_c.shape[0] == pad_f.shape[0] == 5
    assert torch.equal(pad_c.sum(1), pad_f.sum(1))  # also the counterfactual rows' task-masked counts
    assert (pad_f[3:].sum(1) < pad_f[cf_of].sum(1)).all()
    for lc, lf in zip(cache_c.layers, cache_f.layers):
        for a, b in ((lc.keys, lf.keys), (lc.values, lf.values)):  # post-RoPE keys: positions agree too
            for row in range(5):
                torch.testing.assert_close(a[row][:, pad_c[row]], b[row][:, pad_f[row]], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("mode, gamma", [pytest.param(m, g, marks=pytest.mark.slow) for m, g in
                                         (("none", 0.0), ("cfg", 1.5), ("add", 0.5), ("sub", 0.7))] + [("opg", 2.0)])
def test_every_mode_matches_the_lerobot_layout(layouts, make_observations, mode, gamma):
    obs = observations_of(layouts(), make_observations, 1, 9, empty_camera=True)
    params = params_of([(mode, gamma, 0.3)], seed=5)
    compact, full = layouts(compact=True), layouts(compact=False)
    torch.testing.assert_close(compact.sample_actions(compact.prepare(obs, params)),
                               full.sample_actions(full.prepare(obs, params)), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("b", [pytest.param(1, marks=pytest.mark.slow), 3, pytest.param(8, marks=pytest.mark.slow)])
@pytest.mark.parametrize("empty_camera", [False, True])
@pytest.mark.parametrize("placement", ["forward", "cache"])
def test_mixed_batches_match_the_lerobot_layout(layouts, make_observations, placement, empty_camera, b):
    """Prompts of different lengths, every mode, CCR on some rows: the compact prefix changes no action."""
    obs = observations_of(layouts(), make_observations, b, 10 + b, empty_camera, prompts=[MEDIUM, SHORT, "open it"])
    params = params_of(MIXED[1:b + 1] if b < 8 else MIXED, seed=b)
    compact, full = layouts(placement, compact=True), layouts(placement, compact=False)
    small, big = compact.prepare(obs, params), full.prepare(obs, params)
    assert small.tokens.shape[1] < big.tokens.shape[1] or len(small.images) < len(big.images)
    got, want = compact.sample_actions(small), full.sample_actions(big)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    if b > 1:
        assert (want[1] - want[0]).abs().max() > 1e-3  # the rows do differ: the comparison is not of constants


def test_a_request_does_not_depend_on_the_other_prompts_of_its_batch(layouts, make_observations):
    """A short prompt alone, beside short prompts and beside a long one (a longer prompt bucket): the same actions,
    on one engine (its Euler buffers per prefix length are reused, not overwritten)."""
    eng = layouts("forward", compact=True)
    obs = observations_of(eng, make_observations, 3, 2, empty_camera=False)
    mine = {**obs[0], "task": SHORT}
    params = params_of([("opg", 2.0, 0.15), ("cfg", 1.5, 0.2), ("none", 0.0, 0.0)], seed=7)
    lengths, results = [], []
    for batch in ([mine], [mine, {**obs[1], "task": SHORT}, {**obs[2], "task": "open it"}],
                  [mine, {**obs[1], "task": LONG}, obs[2]], [mine]):
        prepared = eng.prepare(batch, params[:len(batch)])
        lengths.append(prepared.tokens.shape[1])
        results.append(eng.sample_actions(prepared)[0])
    assert lengths[0] == lengths[1] < lengths[2] and lengths[2] % PROMPT_BUCKET == 0
    for other in results[1:]:
        torch.testing.assert_close(other, results[0], atol=1e-5, rtol=1e-5)
