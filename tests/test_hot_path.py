"""The hot path (expert against a cache written once, sync-free Euler loop, batched preparation) against the
reference path it replaced (model/engine/reference.py: lerobot's denoise_step and euler_integrate), on the tiny checkpoint."""

import threading
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from cofact_server.model.checkpoints.loading import load_policy
from cofact_server.model.engine import euler_loop as euler_module
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.options import EngineOptionError, EngineOptions, row_bucket_list
from cofact_server.model.engine.preparation import BatchPreparer
from cofact_server.model.engine.reference import reference_predict, reference_prepare, reference_sample_actions
from cofact_server.model.params import CofactParams

MIXED = [("none", 0.0, 0.0), ("opg", 2.0, 0.15), ("cfg", 1.5, 0.0), ("add", 0.5, 0.1), ("sub", 0.7, 0.0),
         ("opg", 3.0, 0.0), ("none", 0.0, 0.2), ("opg", 1.0, 1.0)]


def params_of(rows, seed=0):
    return [CofactParams(mode, gamma, beta, seed=seed + i) for i, (mode, gamma, beta) in enumerate(rows)]


def engine(tiny_engine, **options):
    ccr = options.pop("ccr", {})
    return CofactPI05(tiny_engine.loaded, EngineOptions(**options), ccr_settings=tiny_engine.ccr.overridden(**ccr))


# ------------------------------------------------------------------ unchanged results
@pytest.mark.parametrize("attention", ["sdpa", pytest.param("eager", marks=pytest.mark.slow)])
@pytest.mark.parametrize("placement, layers", [("forward", None), ("forward", (1, 3)), ("cache", (1, 3))])
def test_mixed_batch_matches_the_reference_path(tiny_engine, make_observations, attention, placement, layers):
    eng = engine(tiny_engine, attention=attention, ccr={"placement": placement, "layers": layers})
    obs, params = make_observations(eng, 8, seed=21), params_of(MIXED)
    fast = eng.sample_actions(eng.prepare(obs, params))
    ref = reference_sample_actions(eng, reference_prepare(eng, obs), params)
    torch.testing.assert_close(fast, ref, atol=1e-5, rtol=1e-5)
    assert (ref[1] - ref[0]).abs().max() > 1e-3  # the rows do differ: the comparison is not of constants


@pytest.mark.parametrize("mode, gamma", [("none", 0.0), ("opg", 2.0), ("cfg", 1.5), ("add", 0.5), ("sub", 0.7)])
@pytest.mark.parametrize("beta", [0.0, 0.3])
@pytest.mark.parametrize("b", [pytest.param(1, marks=pytest.mark.slow), pytest.param(3, marks=pytest.mark.slow), 4])
def test_every_mode_matches_the_reference_path(tiny_engine, make_observations, mode, gamma, beta, b):
    obs, params = make_observations(tiny_engine, b, seed=b), params_of([(mode, gamma, beta)] * b, seed=40)
    batch = tiny_engine.prepare(obs, params)
    torch.testing.assert_close(tiny_engine.sample_actions(batch), reference_sample_actions(tiny_engine, batch, params),
                               atol=1e-5, rtol=1e-5)


def test_predict_matches_the_reference_predict(tiny_engine, make_observations):
    obs, params = make_observations(tiny_engine, 5, seed=8), params_of(MIXED[:5], seed=3)
    fast = tiny_engine.predict(obs, params)
    np.testing.assert_allclose(fast, reference_predict(tiny_engine, obs, params), atol=1e-5, rtol=1e-5)
    listed = tiny_engine.run_prepared(tiny_engine.prepare(obs, params))
    assert len(listed) == 5 and all(np.array_equal(a, f) for a, f in zip(listed, fast))


def test_padding_to_a_bucket_changes_no_row(tiny_engine, make_observations):
    obs, params = make_observations(tiny_engine, 3, seed=5), params_of(MIXED[1:4])  # 3 factual + 3 guided rows
    padded, exact = engine(tiny_engine), engine(tiny_engine, row_buckets=(1, 6))
    batch = padded.prepare(obs, params)
    assert batch.plan.rows == 6 and batch.plan.padded_rows == 8
    assert exact.prepare(obs, params).plan.padded_rows == 6
    torch.testing.assert_close(padded.sample_actions(batch), exact.sample_actions(batch), atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_compiled_expert_step_matches_on_the_cpu(tiny_engine, make_observations):
    obs, params = make_observations(tiny_engine, 2, seed=6), params_of(MIXED[1:3])
    batch = tiny_engine.prepare(obs, params)
    compiled = engine(tiny_engine, compile=True)
    torch.testing.assert_close(compiled.sample_actions(batch), reference_sample_actions(tiny_engine, batch, params),
                               atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------ preparation
def test_preparation_gives_the_reference_inputs(tiny_engine, make_observations):
    obs = make_observations(tiny_engine, 4, seed=2)
    obs[1] = {**obs[1], "observation.images.image": np.random.default_rng(1).integers(0, 256, (180, 320, 3), np.uint8)}
    obs[2] = {**obs[2], "observation.images.wrist_image":
              torch.rand(3, 224, 224, generator=torch.Generator().manual_seed(0))}  # float [3, H, W] in [0, 1]
    lerobot_layout = BatchPreparer(tiny_engine.loaded, tiny_engine.device, compact=False)
    fast, compact, ref = lerobot_layout(obs), tiny_engine.prepare(obs), reference_prepare(tiny_engine, obs)
    for a, b in zip(fast.images + fast.image_masks, ref.images + ref.image_masks):
        assert a.shape == b.shape and torch.allclose(a.float(), b.float(), atol=1e-6, rtol=0)
    length = compact.tokens.shape[1]
    assert length < ref.tokens.shape[1] and length % 16 == 0 and ref.token_masks[:, length:].sum() == 0
    for name in ("tokens", "token_masks", "task_masks"):
        assert torch.equal(getattr(fast, name), getattr(ref, name)), name
        assert torch.equal(getattr(compact, name), getattr(ref, name)[:, :length]), name


def test_a_missing_camera_is_prepared_as_lerobot_pads_it_or_left_out(tiny_engine, make_observations):
    obs = [{k: v for k, v in o.items() if k != "observation.images.image"} for o in make_observations(tiny_engine, 2)]
    lerobot_layout = BatchPreparer(tiny_engine.loaded, tiny_engine.device, compact=False)
    fast, ref = lerobot_layout(obs), reference_prepare(tiny_engine, obs)
    assert [m.tolist() for m in fast.image_masks] == [m.tolist() for m in ref.image_masks] == [[True] * 2, [False] * 2]
    assert all(torch.equal(a, b) for a, b in zip(fast.images, ref.images))
    compact = tiny_engine.prepare(obs)  # the compact layout: the present camera only
    assert [m.tolist() for m in compact.image_masks] == [[True] * 2] and torch.equal(compact.images[0], ref.images[0])


def test_preparation_on_another_thread_overlaps_compute_and_changes_nothing(tiny_engine, make_observations):
    batches = [(make_observations(tiny_engine, 2, seed=s), params_of(MIXED[s:s + 2], seed=s)) for s in range(3)]
    alone = [tiny_engine.predict(o, p) for o, p in batches]
    prepared = [tiny_engine.prepare(*batches[0])]
    results = []
    for i in range(len(batches)):
        nxt = threading.Thread(target=lambda i=i: prepared.append(tiny_engine.prepare(*batches[i + 1])))
        if i + 1 < len(batches):
            nxt.start()  # the next batch's host work while this one computes
        results.append(np.stack(tiny_engine.run_prepared(prepared[i])))
        if i + 1 < len(batches):
            nxt.join()
    for got, want in zip(results, alone):
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_preparation_has_processor_instances_of_its_own(tiny_engine):
    own = {id(s) for s in tiny_engine.preparer.state_and_prompt.steps} | {id(tiny_engine.preparer.tokenizer_step)}
    assert not own & {id(s) for s in tiny_engine.loaded.preprocessor.steps}


# ------------------------------------------------------------------ no cache copies, no syncs in the loop
class _RecordOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops: list[tuple[str, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        size = out.numel() if isinstance(out, torch.Tensor) else 0
        self.ops.append((func.overloadpacket.__name__, size))
        return out


class _RecordFactories(TorchFunctionMode):
    """Calls that build tensors from Python data (each a host-to-device copy off the CPU)."""

    FACTORIES = {torch.tensor, torch.as_tensor, torch.from_numpy, torch.asarray, torch.Tensor.tolist, torch.Tensor.item}

    def __init__(self):
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in self.FACTORIES:
            self.calls.append(getattr(func, "__name__", str(func)))
        return func(*args, **(kwargs or {}))


@contextmanager
def recording_the_loop(monkeypatch, function_name, module):
    """Run `module.function_name` (the Euler loop) under op and factory recorders."""
    ops, factories = _RecordOps(), _RecordFactories()
    original = getattr(module, function_name)

    def recorded(*args, **kwargs):
        with factories, ops:
            return original(*args, **kwargs)

    monkeypatch.setattr(module, function_name, recorded)
    yield ops, factories


HOST_SYNCS = {"nonzero", "_local_scalar_dense", "item", "lift_fresh", "lift_fresh_copy", "masked_select"}


def test_the_euler_loop_makes_no_tensors_from_python_data_and_no_host_syncs(tiny_engine, make_observations,
                                                                         monkeypatch):
    obs, params = make_observations(tiny_engine, 8, seed=21), params_of(MIXED)
    batch = tiny_engine.prepare(obs, params)
    with recording_the_loop(monkeypatch, "euler_loop", euler_module) as (ops, factories):
        tiny_engine.sample_actions(batch)
    assert len(ops.ops) > 100 and factories.calls == []
    assert not {name for name, _ in ops.ops} & HOST_SYNCS


def test_the_reference_loop_shows_what_the_recorders_catch(tiny_engine, make_observations, monkeypatch):
    from cofact_server.model.engine import reference

    obs, params = make_observations(tiny_engine, 8, seed=21), params_of(MIXED)
    batch = tiny_engine.prepare(obs, params)
    with recording_the_loop(monkeypatch, "euler_integrate", reference) as (ops, factories):
        reference_sample_actions(tiny_engine, batch, params)
    assert "tensor" in factories.calls and "nonzero" in {name for name, _ in ops.ops}
    assert max(size for name, size in ops.ops if name in ("clone", "cat")) >= _one_layer_cache_numel(tiny_engine, 16)


def _one_layer_cache_numel(eng, rows):
    attn = eng.model.paligemma_with_expert.gemma_expert.model.layers[0].self_attn
    kv_heads = attn.k_proj.out_features // attn.head_dim
    n_img = 2 * (224 // 16) ** 2
    return rows * kv_heads * (n_img + eng.config.tokenizer_max_length) * attn.head_dim


def test_no_step_copies_the_prefix_cache(tiny_engine, make_observations, monkeypatch):
    obs, params = make_observations(tiny_engine, 8, seed=21), params_of(MIXED)
    batch = tiny_engine.prepare(obs, params)
    rows = batch.plan.padded_rows
    with recording_the_loop(monkeypatch, "euler_loop", euler_module) as (ops, _):
        tiny_engine.sample_actions(batch)
    # in-place writes (copy_ into the action slots) return views of L slots; nothing else may be cache-sized
    out_of_place = [(name, size) for name, size in ops.ops if not name.endswith("_")]
    assert max(size for _, size in out_of_place) < _one_layer_cache_numel(tiny_engine, rows)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA sync counting needs CUDA")
def test_the_euler_loop_does_not_synchronise_on_cuda(make_observations):
    eng = CofactPI05(load_policy(device="cuda", dtype="float32"))
    obs, params = make_observations(eng, 8, seed=21), params_of(MIXED)
    batch = eng.prepare(obs, params)
    eng.sample_actions(batch)  # warm-up (lazy initialisation may sync)
    original = euler_module.euler_loop

    def strict(*args, **kwargs):
        torch.cuda.set_sync_debug_mode("error")
        try:
            return original(*args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    euler_module.euler_loop = strict
    try:
        eng.sample_actions(batch)
    finally:
        euler_module.euler_loop = original


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need CUDA")
def test_cuda_graphs_replay_the_eager_results(make_observations):
    loaded = load_policy(device="cuda", dtype="float32")
    eager, graphs = CofactPI05(loaded), CofactPI05(loaded, EngineOptions(cuda_graphs=True))
    for seed in (1, 2):  # the second batch replays the graph captured for the first's bucket
        obs, params = make_observations(eager, 8, seed=seed), params_of(MIXED, seed=seed)
        batch = eager.prepare(obs, params)
        torch.testing.assert_close(graphs.sample_actions(batch), eager.sample_actions(batch), atol=1e-5, rtol=1e-5)
    assert [rows for rows, _ in graphs.euler._graphs] == [16]  # noqa: SLF001  (one prompt bucket, one graph)


# ------------------------------------------------------------------ options
def test_cuda_graphs_are_refused_on_the_cpu_in_one_line(tiny_engine):
    with pytest.raises(EngineOptionError) as refused:
        CofactPI05(tiny_engine.loaded, EngineOptions(cuda_graphs=True))
    assert isinstance(refused.value, ValueError) and "\n" not in str(refused.value)
    assert str(refused.value).startswith("--cuda-graphs needs a CUDA device")


@pytest.mark.parametrize("bad, flag", [({"attention": "flash"}, "--attention"), ({"vision_dtype": "int8"},
                                       "--vision-dtype"), ({"row_buckets": (0, 4)}, "--row-buckets")])
def test_bad_options_name_their_flag(bad, flag):
    with pytest.raises(EngineOptionError, match=flag):
        EngineOptions(**bad)


def test_every_option_has_help_for_its_flag():
    import dataclasses

    for f in dataclasses.fields(EngineOptions):
        assert f.metadata["help"] and f.name.isidentifier() and f.name == f.name.lower()
    assert row_bucket_list("8,2,2,16") == (2, 8, 16)
    assert EngineOptions(row_buckets=(8, 2)).bucket(3) == 8


def test_bfloat16_vision_runs_the_tower_in_bfloat16_and_stays_close(tiny_engine, make_observations):
    loaded = load_policy(device="cpu", dtype="float32")  # its own weights: the cast is in place
    eng = CofactPI05(loaded, EngineOptions(vision_dtype="bfloat16"))
    tower = loaded.policy.model.paligemma_with_expert.paligemma.model.vision_tower
    assert next(tower.parameters()).dtype == torch.bfloat16 and tiny_engine.vision_dtype == torch.float32
    obs, params = make_observations(eng, 4, seed=9), params_of(MIXED[:4])
    f32 = tiny_engine.sample_actions(tiny_engine.prepare(obs, params))
    bf16 = eng.sample_actions(eng.prepare(obs, params))
    gap = (bf16 - f32).abs().max().item()
    assert 0 < gap < 0.05 * f32.abs().max().item()
