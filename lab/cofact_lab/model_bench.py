"""Latency of the CofactPI05 modes on one device: none, opg, ccr, opg+ccr at several batch sizes.

Prints the median of repeated runs, the ratio of each mode to plain pi0.5 (none) measured in
the same run, and the share of time spent in the CCR eigen-solve; opg+ccr runs with both CCR
placements (forward: inside the backbone pass, cache: after it). Also prints how far the two
placements' actions are apart as a share of CCR's own effect, how many bias directions each
threshold rule keeps on the checkpoint's K/V, and the eigen-solve alone at the checkpoint's
shapes and at pi0.5's (batch x 2 layers x K/V x 256 x 256). Writes JSON (and a PNG plot) to --out.

--compare instead times the hot path against the reference path it replaced (model/engine/reference.py:
lerobot's denoise_step with its per-step cache copies, eager expert attention, guidance by index;
images one at a time and two tokenisations), in the same process and interleaved: preparation,
prefix, CCR, denoise and the total (preparation + sample_actions) per mode at each batch size, with
the ratios; "padded" is the hot path in lerobot's prefix layout (empty cameras and prompt padding
computed and masked), "after" the compact layout (prefix_layout.py); --compile adds the hot path
with torch.compile of the expert step; it also prints how far bfloat16 vision moves the actions.
--empty-cameras N leaves the checkpoint's last N cameras out of the observations;
--libero-finetuned-shape runs on a tiny random checkpoint with lerobot/pi05_libero_finetuned's inputs
(2 cameras at 256 x 256 + its empty camera, a 200-token budget, state 8, action 7), written to a
temporary directory.

    python bench/bench_model.py [--ckpt DIR] [--device cuda] [--threads 1] [--ccr-layers 2,3]
    python bench/bench_model.py --compare [--compile] [--batches 1,4,8] [--empty-cameras 1] [--modes none,opg+ccr]
    python bench/bench_model.py --compare --libero-finetuned-shape --batches 1,8
    python bench/bench_model.py --compare --cuda-graphs --device cuda --dtype bfloat16 --ckpt DIR --batches 1,8,16
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cofact_client.vocabulary import PRESETS
from cofact_server.model.checkpoints.key_maps import EMPTY_CAMERA_PREFIX
from cofact_server.model.checkpoints.loading import default_device, load_policy
from cofact_server.model.engine.cofact_pi05 import CofactPI05
from cofact_server.model.engine.counterfactual import backbone_head_dim, stacked_kv
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.engine.reference import reference_prepare, reference_sample_actions
from cofact_server.model.engine.vision_dtype import set_vision_dtype, vision_modules
from cofact_server.model.method import ccr
from cofact_server.model.method.ccr import PAPER_HEAD_DIM, PAPER_LAYERS
from cofact_server.model.params import CofactParams

MODES = {name: CofactParams(**PRESETS[name]) for name in ("none", "opg", "ccr", "opg+ccr")}
# (eps_mode, eps) rules whose kept directions are counted; the first is the default
THRESHOLD_RULES = (("relative", 1e-3), ("absolute", 1e-3), ("absolute", 0.0))


def fed_cameras(engine: CofactPI05, empty: int = 0) -> list[str]:
    """The cameras the observations carry: all but lerobot's empty_camera_N features and the last `empty` others."""
    keys = [k for k in engine.image_keys if not k.startswith(EMPTY_CAMERA_PREFIX)]
    return keys[:len(keys) - empty]


def observations(engine: CofactPI05, n: int, empty: int = 0) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        obs = {k: rng.integers(0, 256, (*engine.config.image_features[k].shape[1:], 3), dtype=np.uint8)
               for k in fed_cameras(engine, empty)}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = "put the red cube on the plate"
        out.append(obs)
    return out


def time_mode(engine: CofactPI05, batch, params: CofactParams, repeats: int) -> tuple[float, float]:
    """Median seconds of sample_actions, and the median share spent in CCR (profiling on)."""
    ps = [params] * len(batch)
    engine.sample_actions(batch, ps)  # warm-up
    times, shares = [], []
    for _ in range(repeats):
        engine.profile = True
        t0 = time.perf_counter()
        engine.sample_actions(batch, ps)
        dt = time.perf_counter() - t0
        engine.profile = False
        times.append(dt)
        shares.append(engine.timings.seconds.get("ccr", 0.0) / dt)
    return statistics.median(times), statistics.median(shares)


def time_eigh(n: int, d: int, device: torch.device, repeats: int, top_k: int) -> float:
    """Median seconds of the CCR eigen-solve alone on n symmetric d x d matrices."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, d, d, generator=gen).to(device)
    delta = a + a.transpose(-1, -2)
    ccr.covariance_bias_basis(delta, top_k=top_k)
    ts = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        ccr.covariance_bias_basis(delta, top_k=top_k)
        _sync(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def placement_gap(engines: dict[str, CofactPI05], batch, beta: float) -> float:
    """||a_forward - a_cache|| / ||a_forward - a_none||: how much of CCR's effect on the actions depends on where
    it acts (same noise for all three)."""
    n = len(batch)
    params = [CofactParams(mode="none", gamma=0.0, beta=beta, seed=i) for i in range(n)]
    plain = engines["forward"].sample_actions(batch, [CofactParams(mode="none", gamma=0.0, beta=0.0, seed=i)
                                                      for i in range(n)])
    fwd, cache = (engines[k].sample_actions(batch, params) for k in ("forward", "cache"))
    return float((fwd - cache).norm() / (fwd - plain).norm().clamp_min(1e-30))


@torch.no_grad()
def directions_kept(engine: CofactPI05, batch) -> dict[str, dict[str, float]]:
    """Per threshold rule, the bias directions of Cov(cf) - Cov(f) on the chosen layers' K/V (no CCR applied):
    mean, min and max over samples x layers x K/V x kv-heads, before and after the top_k cap."""
    b = len(batch)
    pad_masks, cache = engine._prefix(batch, list(range(b)))  # noqa: SLF001
    kv = [(cache.layers[layer].keys, cache.layers[layer].values) for layer in engine.ccr.layers]
    f_rows, cf_rows = torch.arange(b, device=engine.device), torch.arange(b, 2 * b, device=engine.device)
    delta = (ccr.masked_covariance(stacked_kv(kv, cf_rows), pad_masks[cf_rows][:, None, :])
             - ccr.masked_covariance(stacked_kv(kv, f_rows), pad_masks[f_rows][:, None, :]))
    evals = torch.linalg.eigh(delta).eigenvalues
    out = {}
    for mode, eps in THRESHOLD_RULES:
        above = (evals > ccr.bias_threshold(evals, eps, mode)).sum(-1).float()
        capped = above.clamp_max(engine.ccr.top_k)
        out[f"{mode} {eps:g}"] = {"mean": above.mean().item(), "min": above.min().item(), "max": above.max().item(),
                                  "capped_mean": capped.mean().item()}
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the bundled tiny one)")
    parser.add_argument("--device", default=default_device())
    parser.add_argument("--dtype", default=None)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--batches", default="1,4,8")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--ccr-layers", default=None, help="comma-separated CCR layers (default: the checkpoint's)")
    parser.add_argument("--compare", action="store_true", help="hot path against the reference path (see above)")
    parser.add_argument("--compile", action="store_true", help="with --compare: also the compiled expert step")
    parser.add_argument("--cuda-graphs", action="store_true", help="with --compare: also the Euler loop as CUDA graphs")
    parser.add_argument("--empty-cameras", type=int, default=0,
                        help="with --compare: leave the checkpoint's last N cameras out of the observations")
    parser.add_argument("--libero-finetuned-shape", action="store_true",
                        help="with --compare: a tiny random checkpoint with pi05_libero_finetuned's inputs")
    parser.add_argument("--modes", default=",".join(MODES), help="with --compare: the modes to time")
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    unknown = sorted(set(args.modes.split(",")) - set(MODES))
    if unknown:
        parser.error(f"--modes: unknown {unknown}; expected some of {list(MODES)}")
    if args.libero_finetuned_shape:
        from cofact_server.model.checkpoints.make_tiny import LIBERO_FINETUNED_SHAPE, make_tiny_checkpoint

        args.ckpt = str(make_tiny_checkpoint(Path(tempfile.mkdtemp(prefix="pi05_libero_shaped_")) / "ckpt",
                                             **LIBERO_FINETUNED_SHAPE))
    engine = CofactPI05(load_policy(args.ckpt, device=args.device, dtype=args.dtype))
    if args.ccr_layers:
        engine.ccr = engine.ccr.overridden(layers=tuple(int(x) for x in args.ccr_layers.split(","))).check_depth(
            engine.depth)
    if args.compare:
        return compare(engine, args)
    engines = {placement: CofactPI05(engine.loaded, ccr_settings=engine.ccr.overridden(placement=placement))
               for placement in ccr.PLACEMENTS}
    device_name = torch.cuda.get_device_name() if engine.device.type == "cuda" else f"cpu, {args.threads} thread(s)"
    print(f"checkpoint {engine.loaded.path}  device {device_name}  dtype {next(engine.policy.parameters()).dtype}  "
          f"CCR {engine.ccr.describe()}  median of {args.repeats}")
    rows = []
    header = f"{'batch':>5} {'mode':>15} {'ms':>9} {'x none':>7} {'ccr share':>9}"
    print(header)
    batch_sizes = [int(b) for b in args.batches.split(",")]
    for bs in batch_sizes:
        batch = engine.prepare(observations(engine, bs))
        base = None
        runs = [(name, params, "forward") for name, params in MODES.items()] + [("opg+ccr", MODES["opg+ccr"], "cache")]
        for name, params, placement in runs:
            label = name if placement == "forward" else f"{name} ({placement})"
            sec, share = time_mode(engines[placement], batch, params, args.repeats)
            base = sec if name == "none" else base
            rows.append({"batch": bs, "mode": label, "placement": placement, "median_s": sec,
                         "ratio_to_none": sec / base, "ccr_share": share})
            print(f"{bs:>5} {label:>15} {sec * 1e3:9.1f} {sec / base:7.2f} {share:9.1%}", flush=True)
    batch = engine.prepare(observations(engine, max(batch_sizes)))
    gaps = {beta: placement_gap(engines, batch, beta) for beta in (0.15, 1.0)}
    for beta, gap in gaps.items():
        print(f"placements apart at beta {beta:g} (layers {list(engine.ccr.layers)}, batch {len(batch)}): "
              f"||forward - cache|| / ||forward - none|| = {gap:.3f}")
    kept = directions_kept(engine, batch)
    for rule, k in kept.items():
        print(f"bias directions kept, eps {rule}: mean {k['mean']:.1f} (min {k['min']:.0f}, max {k['max']:.0f}) "
              f"of head_dim {backbone_head_dim(engine.model)}; {k['capped_mean']:.1f} after top_k "
              f"{engine.ccr.top_k}", flush=True)
    cfg = engine.model.paligemma_with_expert.paligemma.config.text_config
    solvers = {}
    for bs in batch_sizes:
        shapes = {"checkpoint": (bs * len(engine.ccr.layers) * 2 * cfg.num_key_value_heads, cfg.head_dim),
                  "pi0.5": (bs * len(PAPER_LAYERS) * 2, PAPER_HEAD_DIM)}
        solvers[bs] = {name: {"matrices": n, "d": d, "median_s": time_eigh(n, d, engine.device, args.repeats,
                                                                          engine.ccr.top_k)}
                       for name, (n, d) in shapes.items()}
        print(f"eigen-solve alone (eigh), batch {bs}: " + ", ".join(
            f"{name} {v['matrices']} x {v['d']}x{v['d']} {v['median_s'] * 1e3:.2f} ms"
            for name, v in solvers[bs].items()), flush=True)
    full1 = next(r for r in rows if r["batch"] == batch_sizes[0] and r["mode"] == "opg+ccr")["ratio_to_none"]
    print(f"full/none at batch {batch_sizes[0]}: {full1:.2f}  (target <= 1.8)")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name, "checkpoint": str(engine.loaded.path), "ccr": engine.ccr.describe(),
              "rows": rows, "placement_gap": gaps, "directions_kept": kept, "eigh_seconds": solvers,
              "argv": sys.argv[1:]}
    (args.out / "bench_model.json").write_text(json.dumps(result, indent=2))
    _plot(rows, batch_sizes, args.out / "bench_model.png", device_name)
    print(f"wrote {args.out / 'bench_model.json'} and bench_model.png")


PHASES = ("preparation", "prefix", "ccr", "denoise", "total")


def _phases(engine: CofactPI05, run) -> dict[str, float]:
    """Seconds per phase of one call of run() with the engine profiling (prefix includes ccr)."""
    engine.profile = True
    try:
        run()
    finally:
        engine.profile = False
    return dict(engine.timings.seconds)


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def compare_point(engine: CofactPI05, variants: dict[str, CofactPI05], obs: list[dict], params: list[CofactParams],
                  repeats: int) -> dict[str, dict[str, float]]:
    """Median ms per phase for the reference path ("before"), the hot path ("after") and its variants (compiled,
    CUDA graphs), runs interleaved so that drift in the machine's load hits them alike."""
    paths = {"before": (engine, lambda: reference_prepare(engine, obs),
                        lambda b: reference_sample_actions(engine, b, params))}
    for name, eng in {"after": engine, **variants}.items():
        paths[name] = (eng, lambda e=eng: e.prepare(obs, params), lambda b, e=eng: e.sample_actions(b))
    samples: dict[str, list[dict[str, float]]] = {name: [] for name in paths}
    for r in range(repeats + 1):  # the first round warms up
        for name, (eng, prepare, sample) in paths.items():
            box = {}
            prep = _time(lambda: box.setdefault("batch", prepare()))  # noqa: B023
            t0 = time.perf_counter()
            phases = _phases(eng, lambda: sample(box["batch"]))  # noqa: B023
            total = prep + time.perf_counter() - t0
            if r:
                samples[name].append({"preparation": prep, **phases, "total": total})
    return {name: {ph: statistics.median(s.get(ph, 0.0) for s in rows) * 1e3 for ph in PHASES}
            for name, rows in samples.items()}


def vision_dtype_gap(engine: CofactPI05) -> float:
    """max |a_bf16-vision - a_f32-vision| over a batch of 4 opg+ccr requests, relative to max |a|.

    On the engine's own model: the vision tower and projector are cast to float32, then to bfloat16, then given back
    their own weights. (An engine per dtype would share the tower, which follows the model's dtype on CUDA, so both
    would run bfloat16; a second loaded model would double the memory.)"""
    tower, projector = vision_modules(engine.model)
    kept = [{k: v.detach().to("cpu", copy=True) for k, v in m.state_dict().items()} for m in (tower, projector)]
    obs = observations(engine, 4)
    params = [CofactParams(mode="opg", gamma=2.0, beta=0.15, seed=i) for i in range(4)]
    try:
        actions = {}
        for dtype in (torch.float32, torch.bfloat16):
            set_vision_dtype(engine.model, dtype)
            actions[dtype] = engine.sample_actions(engine.prepare(obs, params))
    finally:
        set_vision_dtype(engine.model, engine.vision_dtype)
        for module, state in zip((tower, projector), kept):
            module.load_state_dict(state)
    ref = actions[torch.float32]
    return float((actions[torch.bfloat16] - ref).abs().max() / ref.abs().max())


def prefix_tokens(engine: CofactPI05, obs: list[dict]) -> tuple[int, int]:
    """(real, computed) prefix tokens per request of a batch, in the engine's prefix layout."""
    with torch.no_grad():
        pad_masks, _ = engine._prefix(engine.prepare(obs), [])  # noqa: SLF001
    return round(pad_masks.sum().item() / len(obs)), pad_masks.shape[1]


def compare(engine: CofactPI05, args) -> None:
    # the hot path in lerobot's prefix layout: what the compact layout ("after") is measured against
    padded = CofactPI05(engine.loaded, ccr_settings=engine.ccr, compact_prefix=False)
    variants = {"padded": padded}
    if args.compile:
        variants["compiled"] = CofactPI05(engine.loaded, EngineOptions(compile=True), ccr_settings=engine.ccr)
    if args.cuda_graphs:
        variants["graphs"] = CofactPI05(engine.loaded, EngineOptions(cuda_graphs=True), ccr_settings=engine.ccr)
    threads, load = torch.get_num_threads(), os.getloadavg()
    print(f"hot path against the reference path: checkpoint {engine.loaded.path}, device {engine.device}, "
          f"dtype {next(engine.policy.parameters()).dtype}, torch {torch.__version__}, {threads} torch thread(s), "
          f"{os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, median of {args.repeats}")
    fed = fed_cameras(engine, args.empty_cameras)
    real, computed = prefix_tokens(engine, observations(engine, 1, args.empty_cameras))
    _, computed_padded = prefix_tokens(padded, observations(engine, 1, args.empty_cameras))
    print(f"cameras fed {len(fed)} of {len(engine.image_keys)} ({', '.join(fed)}); prefix tokens per request: "
          f"{real} real, {computed} computed (compact), {computed_padded} computed (padded)")
    first = observations(engine, 1, args.empty_cameras)
    for name, eng in variants.items():
        if name == "padded":
            continue
        t = _time(lambda e=eng: e.sample_actions(e.prepare(first, [MODES["opg+ccr"]])))
        print(f"{name}: first call (compiling or capturing bucket 2) {t:.1f} s; every bucket does so once, "
              "in the warm-up round below")
    cols = ["before", "padded", "after", *(v for v in variants if v != "padded")]
    pairs = [("before", "after"), ("padded", "after"), *(("before", c) for c in cols[3:])]
    header = f"{'batch':>5} {'mode':>8} {'phase':>11} " + " ".join(f"{c + ' ms':>12}" for c in cols)
    print(header + "".join(f" {a + '/' + c:>15}" for a, c in pairs))
    rows = []
    for b in (int(x) for x in args.batches.split(",")):
        obs = observations(engine, b, args.empty_cameras)
        for mode, p in ((m, MODES[m]) for m in args.modes.split(",")):
            params = [CofactParams(p.mode, p.gamma, p.beta, seed=i) for i in range(b)]
            ms = compare_point(engine, variants, obs, params, args.repeats)
            for phase in PHASES:
                if phase == "ccr" and not p.beta:
                    continue
                line = f"{b:>5} {mode:>8} {phase:>11} " + " ".join(f"{ms[c][phase]:12.1f}" for c in cols)
                line += "".join(f" {ms[a][phase] / ms[c][phase]:14.2f}x" for a, c in pairs)
                print(line, flush=True)
                rows.append({"batch": b, "mode": mode, "phase": phase, **{c: ms[c][phase] for c in cols}})
    gap = vision_dtype_gap(engine)
    print(f"bfloat16 vision against float32 vision (opg+ccr, batch 4): max |difference| of the actions "
          f"= {gap:.2e} of max |action|")
    denoise = {r["batch"]: [] for r in rows}
    for r in rows:
        if r["phase"] == "denoise":
            denoise[r["batch"]].append(r["before"] / r["after"])
    for b, ratios in denoise.items():
        print(f"denoise before/after at batch {b}: {min(ratios):.2f}x to {max(ratios):.2f}x over the modes "
              "(target >= 1.3x)")
    for phase in ("prefix", "total"):
        for b in denoise:
            ratios = [r["padded"] / r["after"] for r in rows if r["batch"] == b and r["phase"] == phase]
            print(f"compact prefix layout, {phase} padded/after at batch {b}: {min(ratios):.2f}x to "
                  f"{max(ratios):.2f}x over the modes")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_model_compare.json").write_text(json.dumps(
        {"threads": threads, "load_average": load, "device": str(engine.device), "checkpoint": str(engine.loaded.path),
         "cameras_fed": fed, "prefix_tokens": {"real": real, "compact": computed, "padded": computed_padded},
         "rows": rows, "vision_bfloat16_gap": gap, "argv": sys.argv[1:]}, indent=2))
    print(f"wrote {args.out / 'bench_model_compare.json'}")


def _plot(rows, batch_sizes, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    labels = list(dict.fromkeys(r["mode"] for r in rows))
    width = 0.8 / len(labels)
    for j, mode in enumerate(labels):
        ys = [next(r["median_s"] for r in rows if r["batch"] == b and r["mode"] == mode) * 1e3 for b in batch_sizes]
        ax.bar(np.arange(len(batch_sizes)) + (j - (len(labels) - 1) / 2) * width, ys, width, label=mode)
    ax.set_xticks(range(len(batch_sizes)), [f"batch {b}" for b in batch_sizes])
    ax.set_ylabel("median latency (ms)")
    ax.set_title(f"CofactPI05 modes ({title})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
