"""What the CUDA kernels of the hot path require, checked on the CPU where the CPU kernels would let it pass:
the attention masks SDPA gets in bfloat16, the row buckets, the warm-up, the capture fallback, RTC's padding."""

from contextlib import contextmanager

import numpy as np
import pytest
import torch

from cofact_server.model.checkpoints.loading import load_policy
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.params import CofactParams

PLAIN, GUIDED = CofactParams("none", 0.0, 0.0, seed=0), CofactParams("opg", 2.0, 0.15, seed=1)



def served_spec(eng):
    """The request schema a server gives the engine's checkpoint under its default key map."""
    from cofact_server.model.checkpoints.key_maps import default_key_map
    from cofact_server.serving.schema import InputSpec

    return InputSpec.for_checkpoint(eng.image_keys, eng.state_dim, default_key_map(eng.image_keys), eng.action_dim,
                                    eng.config.chunk_size)

@contextmanager
def sdpa_calls():
    """Every F.scaled_dot_product_attention call's (query dtype, mask): transformers' backbone and the expert."""
    calls, sdpa = [], torch.nn.functional.scaled_dot_product_attention

    def recording(query, key, value, attn_mask=None, *args, **kwargs):
        calls.append((query.dtype, attn_mask))
        return sdpa(query, key, value, attn_mask, *args, **kwargs)

    torch.nn.functional.scaled_dot_product_attention = recording
    try:
        yield calls
    finally:
        torch.nn.functional.scaled_dot_product_attention = sdpa


def cuda_kernel_refusals(query_dtype: torch.dtype, mask: torch.Tensor | None) -> list[str]:
    """Why CUDA's memory-efficient SDPA kernel (the one a mask selects) would fail or give NaN on this call:
    an additive mask must have the query's dtype, and no query row may have every key masked to -inf (a boolean
    mask is turned into 0 / -inf), or its softmax is 0/0."""
    if mask is None:
        return []
    if mask.dtype == torch.bool:
        return ["a query row with every key masked"] if not mask.any(-1).all() else []
    problems = [] if mask.dtype == query_dtype else [f"{mask.dtype} mask for {query_dtype} queries"]
    if not torch.isfinite(mask).all():
        problems.append("-inf in an additive mask")
    return problems


@pytest.fixture(scope="module")
def bf16_engine():
    return CofactPI05(load_policy(device="cpu", dtype="bfloat16"))


def test_every_bfloat16_attention_call_is_one_the_cuda_kernels_accept(bf16_engine, make_observations):
    eng = bf16_engine
    obs = make_observations(eng, 2, seed=3)
    for o in obs:  # an empty camera and padded prompts: the rows that are fully masked
        o.pop(eng.image_keys[-1])
    with sdpa_calls() as calls:
        actions = eng.predict(obs, [PLAIN, GUIDED])
    assert torch.isfinite(torch.as_tensor(actions)).all()
    masked = [(dtype, mask) for dtype, mask in calls if mask is not None]
    assert any(dtype == torch.bfloat16 and mask.dtype != torch.bool for dtype, mask in masked)  # the prefix pass
    assert any(mask.dtype == torch.bool for _, mask in masked)  # the action expert
    refusals = {p for dtype, mask in masked for p in cuda_kernel_refusals(dtype, mask)}
    assert not refusals


def test_rtc_hands_lerobot_a_prefix_as_wide_as_x_t(tiny_engine, make_libero_observation, to_engine_observation,
                                                   monkeypatch):
    """A prefix narrower than x_t's padded action dims is re-padded by lerobot at every group and Euler step, with
    a tensor built on the CPU and copied to the device; padded once it is used as it is, with the same result."""
    import numpy as np

    from cofact_client.rtc_inputs import RtcInputs

    processor = tiny_engine.rtc.processor
    shapes, denoise_step = [], processor.denoise_step

    def recording(x_t, prev_chunk_left_over, *args, **kwargs):
        shapes.append((tuple(x_t.shape), tuple(prev_chunk_left_over.shape)))
        return denoise_step(x_t, prev_chunk_left_over, *args, **kwargs)

    monkeypatch.setattr(processor, "denoise_step", recording)
    prev = np.random.default_rng(1).normal(0, 0.5, (6, tiny_engine.action_dim)).astype(np.float32)
    obs = [to_engine_observation(make_libero_observation(seed=2))]
    tiny_engine.predict(obs, [CofactParams("opg", 2.0, 0.15, seed=0, rtc=RtcInputs(prev, 2, 5))])
    assert shapes and all(x == prefix for x, prefix in shapes), shapes


# ------------------------------------------------------------------ rotary frequencies in a bfloat16 model
def test_a_bfloat16_load_keeps_every_rotary_table_in_float32(bf16_engine):
    """lerobot's bfloat16 cast casts the rotary inv_freq buffers too (an angle 0.75 rad off at position 544 at
    head_dim 256); the load recomputes them in float32, equal to the float32 model's."""
    from cofact_server.model.checkpoints.rotary import rotary_modules

    fp32 = dict(rotary_modules(load_policy(device="cpu", dtype="float32").policy))
    bf16 = rotary_modules(bf16_engine.policy)
    backbone = bf16_engine.model.paligemma_with_expert.paligemma.model.language_model.layers[0]
    assert backbone.self_attn.q_proj.weight.dtype == torch.bfloat16  # the model is bfloat16
    assert len(bf16) == 2  # the backbone's and the expert's
    for name, module in bf16:
        for table in ("inv_freq", "original_inv_freq"):
            assert getattr(module, table).dtype == torch.float32, (name, table)
            assert torch.equal(getattr(module, table), getattr(fp32[name], table))


# ------------------------------------------------------------------ row buckets and the warm-up
def test_buckets_come_from_max_batch_and_hold_its_largest_batch():
    from cofact_server.model.engine.options import EngineOptionError, EngineOptions, RowsAboveBuckets

    assert EngineOptions().for_max_batch(16).buckets == (1, 2, 4, 8, 16, 32)
    assert EngineOptions().for_max_batch(3).buckets == (1, 2, 4, 6)
    assert EngineOptions().for_max_batch(1).formable_buckets(1) == (1, 2)
    assert EngineOptions(row_buckets=(4, 64)).for_max_batch(16).formable_buckets(16) == (4, 64)
    with pytest.raises(EngineOptionError, match="--row-buckets: the largest, 8 rows, is below the 32 rows"):
        EngineOptions(row_buckets=(2, 8)).for_max_batch(16)
    with pytest.raises(RowsAboveBuckets, match="9 loop rows"):
        EngineOptions(row_buckets=(2, 8)).bucket(9)


def test_a_batch_above_the_largest_bucket_runs_in_parts_that_fit(tiny_engine, make_observations):
    """No static cache (hence no graph or compile) is ever made for a row count outside the buckets, and splitting
    changes no request's actions."""
    from cofact_server.model.engine.options import EngineOptions

    eng = CofactPI05(tiny_engine.loaded, EngineOptions().for_max_batch(2), ccr_settings=tiny_engine.ccr)
    obs = make_observations(eng, 3, seed=8)
    params = [CofactParams("opg", 2.0, 0.15, seed=i) for i in range(3)]  # 6 loop rows, buckets (1, 2, 4)
    together = eng.predict(obs, params)
    assert {rows for rows, _ in eng.euler._static} <= set(eng.options.buckets)  # keyed (rows, prefix length)
    for i in range(3):
        np.testing.assert_allclose(together[i], eng.predict([obs[i]], [params[i]])[0], atol=1e-6, rtol=1e-6)


def test_the_warm_up_fills_every_bucket_a_batch_can_reach(tiny_engine, monkeypatch, caplog):
    """Every row bucket at every prompt bucket a batch can be cut to (the tiny checkpoint's 48-token budget: 32 and
    48; 16 is below any prompt with the state written into it), its time in the log."""
    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.serving.worker import PolicyWorker

    eng = CofactPI05(tiny_engine.loaded, EngineOptions().for_max_batch(2), ccr_settings=tiny_engine.ccr)
    spec = served_spec(eng)
    padded, run = [], eng.euler.run
    monkeypatch.setattr(eng.euler, "run", lambda cache, pad, noise, plan, rtc=None: (
        padded.append((plan.padded_rows, pad.shape[1])), run(cache, pad, noise, plan, rtc))[1])
    worker = PolicyWorker(eng, spec, CofactParams(), max_batch=2)
    with caplog.at_level("INFO", logger="cofact_server.serving.worker"):
        seconds = worker.warmup(every_bucket=True)
    n_image = padded[0][1] - 32
    assert sorted(padded) == [(rows, n_image + prompt) for rows in (1, 2, 4) for prompt in (32, 48)]
    assert seconds > 0 and eng.euler.serving and eng.euler.shapes == sorted(padded)
    assert [r.getMessage().split(":")[0] for r in caplog.records if r.getMessage().startswith("warm-up ")] == [
        f"warm-up {i}/6" for i in range(1, 7)]
    assert any(r.getMessage().startswith("warmed up in ") and "6 shapes" in r.getMessage() for r in caplog.records)


LONG_TASK = " ".join(["pick up the black bowl next to the cookie box and place it on the plate"] * 6)


def test_no_shape_is_first_met_after_ready_for_a_mix_of_prompts_and_batch_sizes(tiny_engine, make_observations):
    """After the full warm-up, batches of 1 and 2 requests, plain and guided, with empty, short and over-budget
    prompts, meet no shape the warm-up did not: cofact_after_ready_total stays 0 for every kind. The same mix after
    a one-batch warm-up is counted (the counter sees what a narrower warm-up misses)."""
    import asyncio

    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.serving.batcher import DynamicBatcher
    from cofact_server.serving.metrics import ServerMetrics
    from cofact_server.serving.worker import PolicyWorker

    obs = make_observations(tiny_engine, 8, seed=12)
    tasks = ["", "go", "put the red cube on the plate", LONG_TASK]
    mix = [({**o, "task": tasks[i % 4]}, CofactParams(("none", "opg", "opg")[i % 3], 2.0, 0.15 * (i % 3 == 2),
                                                      seed=i)) for i, o in enumerate(obs)]

    def served(every_bucket: bool) -> tuple[PolicyWorker, ServerMetrics]:
        eng = CofactPI05(tiny_engine.loaded, EngineOptions().for_max_batch(2), ccr_settings=tiny_engine.ccr)
        spec = served_spec(eng)
        worker, metrics = PolicyWorker(eng, spec, CofactParams(), max_batch=2), ServerMetrics()
        worker.warmup(every_bucket=every_bucket)
        worker.count_after_ready(metrics)

        async def serve():
            batcher = DynamicBatcher(worker, max_batch=2, max_wait_s=0.005, metrics=metrics)
            batcher.start()
            try:
                for size in (1, 2, 2, 1, 2):  # batches of 1 and of 2, one wave at a time
                    wave, mix[:] = mix[:size], mix[size:] + mix[:size]
                    await asyncio.gather(*(batcher.submit(o, p) for o, p in wave))
            finally:
                await batcher.close()

        asyncio.run(serve())
        return worker, metrics

    worker, metrics = served(every_bucket=True)
    text = metrics.render().decode()
    for kind in ("shape", "compile", "capture"):
        assert f'cofact_after_ready_total{{kind="{kind}"}} 0.0' in text
    assert sum(worker.engine.euler.after_ready.values()) == 0
    narrow, narrow_metrics = served(every_bucket=False)
    assert narrow.engine.euler.after_ready["shape"] > 0
    assert f'cofact_after_ready_total{{kind="shape"}} {float(narrow.engine.euler.after_ready["shape"])}' in \
        narrow_metrics.render().decode()


def test_what_a_shape_met_after_ready_makes_is_counted_once(tiny_engine, caplog):
    """With --compile and --cuda-graphs a new shape while serving is a compile and a capture (an RTC batch runs the
    eager loop: no capture); each said once, as a warning."""
    from cofact_server.model.engine.euler_loop import EulerRunner
    from cofact_server.model.engine.expert_step import ExpertStep
    from cofact_server.model.engine.options import EngineOptions

    runner = EulerRunner(ExpertStep(tiny_engine.model, "sdpa"), tiny_engine.action_dim,
                         EngineOptions(compile=True, cuda_graphs=True))
    runner._first_meeting((2, 100), rtc=False)  # noqa: SLF001  (before ready: the warm-up's own)
    runner.serving = True
    seen = []
    runner.on_after_ready = seen.append
    with caplog.at_level("WARNING", logger="cofact_server.model.engine.euler_loop"):
        for key, rtc in [((2, 100), False), ((4, 100), False), ((4, 100), False), ((8, 100), True)]:
            runner._first_meeting(key, rtc=rtc)  # noqa: SLF001
    assert seen == ["shape", "compile", "capture", "shape", "compile"]
    assert dict(runner.after_ready) == {"shape": 2, "compile": 2, "capture": 1}
    assert [r.getMessage() for r in caplog.records] == [
        "first batch of 4 rows x 100 prefix tokens after ready: compile and capture while serving (the warm-up did "
        "not cover this shape)",
        "first batch of 8 rows x 100 prefix tokens after ready: compile while serving (the warm-up did not cover "
        "this shape)"]


# ------------------------------------------------------------------ the hand-off of a prepared batch
def test_the_handoff_reaches_every_tensor_of_a_prepared_batch(tiny_engine, make_libero_observation,
                                                             to_engine_observation):
    """On CUDA each of them is record_stream'ed onto the model's stream (the preparation allocated it on its own)."""
    from cofact_client.rtc_inputs import RtcInputs
    from cofact_server.model.engine.preparation import tensors_of

    prev = np.zeros((5, tiny_engine.action_dim), np.float32)
    obs = [to_engine_observation(make_libero_observation(seed=i)) for i in range(2)]
    batch = tiny_engine.prepare(obs, [GUIDED, CofactParams("none", 0.0, 0.2, seed=2, rtc=RtcInputs(prev, 1, 4))])
    found = {id(t) for t in tensors_of(batch)}
    expected = [*batch.images, *batch.image_masks, batch.tokens, batch.token_masks, batch.task_masks, batch.noise,
                batch.plan.source, batch.plan.uncond, batch.plan.modes, batch.plan.gammas,
                batch.ccr_request.factual_rows, batch.ccr_request.counterfactual_rows, batch.ccr_request.beta,
                *(t for g in batch.rtc.groups for t in (g.rows, g.prefix))]
    assert all(id(t) in found for t in expected)
    assert batch.ready is not None and batch.ready.event is None  # nothing to wait for off CUDA


# ------------------------------------------------------------------ CUDA graph capture: the fallback and its lock
def test_a_bucket_whose_capture_fails_runs_eagerly_while_preparation_runs_alongside(tiny_engine, make_observations,
                                                                                   caplog):
    """The capture is attempted holding the engine's preparation lock (no other thread of the engine uses the device
    meanwhile); when it fails the bucket runs the eager loop, said once, with batches prepared on the batcher's
    preparation thread while the model computes. A CUDA graph cannot exist here, so the capture is one that fails."""
    import asyncio

    from cofact_server.model.engine.euler_loop import EulerRunner
    from cofact_server.model.engine.expert_step import ExpertStep
    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.serving.batcher import DynamicBatcher
    from cofact_server.serving.worker import PolicyWorker

    eng = CofactPI05(tiny_engine.loaded, EngineOptions().for_max_batch(2), ccr_settings=tiny_engine.ccr)
    attempts = []

    def failing_capture(runner, static, x0, plan, pool=None):
        attempts.append((plan.padded_rows, eng._preparing.locked()))  # noqa: SLF001
        raise RuntimeError("operation not permitted when stream is capturing")

    eng.euler = EulerRunner(ExpertStep(eng.model, "sdpa"), eng.action_dim, EngineOptions(cuda_graphs=True),
                            device_lock=eng._preparing, capture=failing_capture)  # noqa: SLF001
    spec = served_spec(eng)
    obs = make_observations(eng, 6, seed=11)
    params = [CofactParams("opg" if i % 2 else "none", 2.0, 0.15 * (i % 3 == 0), seed=i) for i in range(6)]

    async def serve():
        batcher = DynamicBatcher(PolicyWorker(eng, spec, CofactParams(), max_batch=2), max_batch=2, max_wait_s=0.0)
        batcher.start()
        try:
            return await asyncio.gather(*(batcher.submit(o, p) for o, p in zip(obs, params)))
        finally:
            await batcher.close()

    with caplog.at_level("WARNING", logger="cofact_server.model.engine.euler_loop"):
        results = asyncio.run(serve())
    for i, r in enumerate(results):
        np.testing.assert_allclose(r.actions, tiny_engine.predict([obs[i]], [params[i]])[0], atol=1e-5, rtol=1e-5)
    assert attempts and all(locked for _, locked in attempts)
    assert len({rows for rows, _ in attempts}) == len(attempts)  # one attempt per bucket, then eager
    failed = [r.getMessage() for r in caplog.records if "CUDA graph capture failed" in r.getMessage()]
    assert len(failed) == len(attempts)  # each shape said once, and graphs stay off for it
    assert all("CUDA graphs are off for that shape for the rest of the process" in m for m in failed)


# ------------------------------------------------------------------ the benchmarks' GPU parts
def test_bench_models_vision_comparison_runs_float32_against_bfloat16_on_one_model(make_observations):
    """On CUDA the vision tower follows the model's dtype, so two engines on one model compared bfloat16 with
    bfloat16 (a gap of 0); here the tower follows a bfloat16 model the same way, as on CUDA."""
    from cofact_lab import model_bench as bench_model
    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.model.engine.vision_dtype import vision_modules
    eng = CofactPI05(load_policy(device="cpu", dtype="bfloat16"), EngineOptions(vision_dtype="bfloat16"))
    tower = vision_modules(eng.model)[0]
    before = {k: v.clone() for k, v in tower.state_dict().items()}
    gap = bench_model.vision_dtype_gap(eng)
    assert 0 < gap < 0.05
    after = tower.state_dict()
    assert all(after[k].dtype == torch.bfloat16 and torch.equal(after[k], v) for k, v in before.items())


def _gpu_check(tmp_path, *args: str, **env: str):
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "bench" / "gpu_check.sh"
    return subprocess.run([str(script), "--dry-run", "--out", str(tmp_path / "out"), "--ckpt", str(tmp_path / "ckpt"),
                           *args], capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable, **env},
                          timeout=900)


@pytest.mark.slow
@pytest.mark.timeout(900)  # seven steps, each its own process importing torch and lerobot; minutes on a loaded machine
def test_gpu_checks_dry_run_runs_every_step_on_a_libero_layout_checkpoint(tmp_path):
    """Every step of bench/gpu_check.sh on the CPU (tiny dimensions, B = 1 and 2, no graphs): each writes its rows,
    the server's log is kept, nothing is recorded as failed, and the report holds it all."""
    import json

    done = _gpu_check(tmp_path)
    out = tmp_path / "out"
    assert done.returncode == 0, done.stdout[-3000:]
    assert (out / "failures.txt").read_text() == "", (out / "failures.txt").read_text()
    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())  # pi05_libero_finetuned's layout
    shapes = {k: v["shape"] for k, v in config["input_features"].items() if v["type"] == "VISUAL"}
    assert sorted(shapes.values()) == [[3, 224, 224], [3, 256, 256], [3, 256, 256]]
    assert config["tokenizer_max_length"] == 200
    rows = json.loads((out / "gpu_check.json").read_text())["rows"]
    have = {(r["measure"], r["variant"], r["batch"], r["mode"]) for r in rows if r["value"] is not None}
    assert {("latency", "eager", b, m) for b in (1, 2) for m in ("none", "opg", "opg+ccr")} <= have
    assert {("ccr_share", "solver eigh", b, "opg+ccr") for b in (1, 2)} <= have
    from cofact_server.model.method.ccr import SOLVERS

    assert {r["variant"] for r in rows if r["measure"] == "solve"} == set(SOLVERS)
    assert {("bf16_gap", t, 0, m) for t in ("float32 rotary", "bfloat16 rotary") for m in ("none", "opg", "opg+ccr")
            } <= have
    assert {("throughput", "server", c, "mixed") for c in (1, 2)} <= have
    assert {r["mode"] for r in rows if r["measure"] == "after_ready"} == {'{kind="shape"}', '{kind="compile"}',
                                                                          '{kind="capture"}'}
    assert "cofact-serve ready" in (out / "server.log").read_text()
    table = (out / "gpu_check.md").read_text()
    assert "dry run on the CPU" in table and "| latency | eager | 2 | opg+ccr |" in table
    assert "Attention kernels: " in table and "Failures: none" in table


def test_gpu_check_records_what_it_could_not_run_and_still_reports(tmp_path):
    """With its time spent (TOTAL_S=0), every step is recorded as "FAILED: <step>: ..." and the report is still
    written, listing them."""
    done = _gpu_check(tmp_path, TOTAL_S="0")
    assert done.returncode == 0, done.stdout[-2000:]
    failures = (tmp_path / "out" / "failures.txt").read_text().splitlines()
    assert failures == ["FAILED: driver: not run, the check's 0 s are spent"]
    assert "- FAILED: driver: not run" in (tmp_path / "out" / "gpu_check.md").read_text()


def test_gpu_checks_driver_step_without_cuda_says_why_in_one_line(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    from cofact_lab import gpu_check

    assert gpu_check.main(["driver", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "NVIDIA driver not found" in err and f"built for CUDA {torch.version.cuda}" in err


# ------------------------------------------------------------------ on CUDA (skipped without it)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.fixture
def bf16_cuda_engines():
    """The tiny checkpoint in bfloat16 on CUDA, one model run by two engines for batches of up to 8: the eager loop
    and CUDA graphs -> (eager, graphs)."""
    from cofact_server.model.engine.options import EngineOptions

    loaded = load_policy(device="cuda", dtype="bfloat16")
    return (CofactPI05(loaded, EngineOptions().for_max_batch(8)),
            CofactPI05(loaded, EngineOptions(cuda_graphs=True).for_max_batch(8)))


@cuda
def test_bfloat16_on_cuda_runs_sdpa_with_masks_the_kernels_accept_and_graphs_replay_eager(bf16_cuda_engines,
                                                                                          make_observations):
    eager, graphs = bf16_cuda_engines
    obs = make_observations(eager, 4, seed=1)
    for o in obs:
        o.pop(eager.image_keys[-1])
    params = [PLAIN, GUIDED, CofactParams("cfg", 1.5, 0.0, seed=2), CofactParams("opg", 3.0, 0.0, seed=3)]
    with sdpa_calls() as calls:
        a = eager.predict(obs, params)
    assert not {p for dtype, mask in calls for p in cuda_kernel_refusals(dtype, mask)}
    assert np.isfinite(a).all()
    b = graphs.predict(obs, params)
    assert np.abs(a - b).max() <= 1e-3 * np.abs(a).max()


@cuda
def test_preparing_on_another_thread_while_buckets_are_captured(bf16_cuda_engines, make_observations):
    import threading

    eager, graphs = bf16_cuda_engines
    obs = make_observations(eager, 8, seed=4)
    stop, errors = threading.Event(), []

    def keep_preparing():
        try:
            while not stop.is_set():
                graphs.prepare(obs, [GUIDED] * 8)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    preparer = threading.Thread(target=keep_preparing)
    preparer.start()
    try:
        results = {n: graphs.predict(obs[:n], [GUIDED] * n) for n in (1, 2, 3, 4, 8)}  # every bucket captured now
    finally:
        stop.set()
        preparer.join()
    assert not errors and not graphs.euler.eager_shapes
    for n, actions in results.items():
        expected = eager.predict(obs[:n], [GUIDED] * n)
        assert np.abs(actions - expected).max() <= 1e-3 * np.abs(expected).max()


@cuda
def test_a_failed_capture_gives_the_stream_back_and_runs_eagerly(make_observations, monkeypatch):
    from cofact_server.model.engine.options import EngineOptions

    loaded = load_policy(device="cuda", dtype="float32")
    eager = CofactPI05(loaded)
    graphs = CofactPI05(loaded, EngineOptions(cuda_graphs=True))
    loop = graphs.euler.loop

    def syncing_loop(*args, **kwargs):  # a host sync inside the capture invalidates it
        out = loop(*args, **kwargs)
        out.sum().item()
        return out

    monkeypatch.setattr(graphs.euler, "loop", syncing_loop)
    obs = make_observations(eager, 2, seed=5)
    actions = graphs.predict(obs, [PLAIN, GUIDED])
    assert torch.cuda.current_stream() == torch.cuda.default_stream()
    assert {rows for rows, _ in graphs.euler.eager_shapes} == {4}
    np.testing.assert_allclose(actions, eager.predict(obs, [PLAIN, GUIDED]), atol=1e-5, rtol=1e-5)


@cuda
def test_the_cpu_eigen_solve_gives_cuda_tensors_equal_to_cudas():
    from cofact_server.model.method import ccr

    a = torch.randn(4, 256, 256, device="cuda")
    delta = a + a.transpose(-1, -2)
    on_gpu = ccr.covariance_bias_basis(delta, solver="eigh")
    on_cpu = ccr.covariance_bias_basis(delta, solver="eigh-cpu")
    assert on_cpu.device.type == "cuda"
    torch.testing.assert_close(on_cpu.abs(), on_gpu.abs(), atol=1e-3, rtol=0)


def test_row_buckets_below_max_batch_are_refused_at_the_command_line(capsys):
    from cofact_server.serving import cli

    with pytest.raises(SystemExit) as exited:
        cli.main(["--max-batch", "16", "--row-buckets", "1,2,8", "--device", "cpu"])
    err = capsys.readouterr().err.strip()
    assert exited.value.code == 2 and "\n" not in err
    assert err.startswith("cofact-serve: --row-buckets: the largest, 8 rows, is below the 32 rows")


def test_compile_is_allowed_a_compile_per_shape(tiny_engine):
    """TorchDynamo stops compiling a function after 8 shapes and runs it eagerly without a word; a compiled engine
    raises that limit to its shapes (row buckets x prompt buckets)."""
    import torch._dynamo.config as dynamo

    from cofact_server.model.engine.options import EngineOptions
    from cofact_server.model.engine.prefix_layout import prompt_buckets

    before = dynamo.recompile_limit
    try:
        eng = CofactPI05(tiny_engine.loaded, EngineOptions(compile=True).for_max_batch(16),
                         ccr_settings=tiny_engine.ccr)
        shapes = len(eng.options.buckets) * len(prompt_buckets(eng.config.tokenizer_max_length))
        assert shapes == 18 and dynamo.recompile_limit >= shapes > before
    finally:
        dynamo.recompile_limit = before


# ------------------------------------------------------------------ what crosses to the device, and when
def test_images_of_another_size_go_to_the_device_as_uint8_and_are_resized_there(tiny_engine):
    """pi05_libero_finetuned's 256 px cameras for a 224 px model: the host stacks uint8 (a quarter of float32's
    bytes, no float conversion or resize on the host), the device converts and resizes, with lerobot's own resize
    giving the same pixels as on the host before."""
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    from cofact_server.model.engine.preparation import DeviceTransfer, model_pixels

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(3)]
    images.append(rng.integers(0, 256, (3, 240, 320), dtype=np.uint8))  # another size, channels first
    uploaded = []

    class Recording(DeviceTransfer):
        def __call__(self, host):
            uploaded.append((host.dtype, tuple(host.shape)))
            return super().__call__(host)

    pixels = model_pixels(images, (224, 224), torch.device("cpu"), Recording(torch.device("cpu")))
    assert uploaded == [(torch.uint8, (3, 256, 256, 3)), (torch.uint8, (1, 3, 240, 320))]
    host_way = [resize_with_pad_torch(torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255.0, 224, 224)
                for a in images[:3]]
    host_way.append(resize_with_pad_torch(torch.from_numpy(images[3])[None].float() / 255.0, 224, 224))
    torch.testing.assert_close(pixels, torch.cat(host_way) * 2.0 - 1.0, atol=1e-6, rtol=0)
    assert pixels.shape == (4, 3, 224, 224)


def test_the_prefix_pass_makes_no_tensor_from_python_data_of_its_own(tiny_engine, make_observations):
    """The counterfactual rows' index, CCR's rows and betas and the loop's plan are made while the batch is prepared
    (pinned, non-blocking copies on CUDA), none inside the prefix pass (a host-to-device copy, a sync on CUDA).
    lerobot's embed_prefix builds its own attention-mask list there; only the project's own frames are counted."""
    import traceback

    from torch.overrides import TorchFunctionMode

    class Factories(TorchFunctionMode):
        def __init__(self):
            super().__init__()
            self.ours = []

        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func in (torch.tensor, torch.as_tensor, torch.asarray, torch.from_numpy):
                caller = traceback.extract_stack()[-2]
                if "cofact_server" in caller.filename:
                    self.ours.append(f"{caller.filename.rsplit('/', 1)[-1]}:{caller.lineno}")
            return func(*args, **(kwargs or {}))

    obs = make_observations(tiny_engine, 3, seed=4)
    params = [GUIDED, PLAIN, CofactParams("none", 0.0, 0.2, seed=2)]  # a guided row, a CCR-only row
    batch = tiny_engine.prepare(obs, params)
    assert batch.cf_index is not None and batch.cf_index.tolist() == batch.plan.cf_of == [0, 2]
    recorder, prefix = Factories(), tiny_engine._prefix  # noqa: SLF001

    def recorded(*args, **kwargs):
        with recorder:
            return prefix(*args, **kwargs)

    tiny_engine._prefix = recorded  # noqa: SLF001
    try:
        actions = tiny_engine.sample_actions(batch)
    finally:
        del tiny_engine._prefix  # noqa: SLF001
    assert recorder.ours == []
    torch.testing.assert_close(actions, tiny_engine.sample_actions(tiny_engine.prepare(obs, params)))
