"""The GPU check: what a lab runs first on a CUDA machine, in under 10 minutes (bench/gpu_check.sh runs this).

On the tiny checkpoint and on a full-size pi0.5 with random weights (made by cofact-make-random-pi05 into
--fullsize unless it exists), both in bfloat16:
  1. B = 1 latency of none / opg / opg+ccr: eager, with --cuda-graphs, with --compile;
  2. the graph's and the compiled step's actions against eager: max |difference| / max |action| against the
     tolerance stated below (bfloat16);
  3. the CCR eigen-solve's share of an opg+ccr batch at B = 1, 8, 16, for each --ccr-solver;
  4. B = 8 and 16 throughput through cofact-serve (--max-batch 16, 8 and 16 closed-loop websocket clients).
Writes gpu_check.json and gpu_check.md (one table) to --out; the README puts them next to the floors: reading the
full-size weights once takes 4.9 ms on an H100, and a CofactVLA request about 12 ms.

--dry-run does everything up to the first CUDA call on the CPU: the plan, the full-size checkpoint's make command,
the server's command line checked by cofact-serve's own parser, one eager pass of the tiny checkpoint through the
same measurement code (compile and graphs skipped: too slow on a CPU / CUDA only), and both files.

    bench/gpu_check.sh [--out bench/results/gpu_check] [--fullsize out/pi05_random] [--skip-fullsize]
                       [--variants eager,cuda-graphs,compile]
    python bench/gpu_check.py --dry-run
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from cofact_server.model.checkpoints.loading import load_policy  # noqa: E402
from cofact_server.model.engine.cofact_pi05 import CofactPI05  # noqa: E402
from cofact_server.model.engine.options import EngineOptions  # noqa: E402
from cofact_server.model.params import CofactParams  # noqa: E402

MODES = {"none": CofactParams("none", 0.0, 0.0), "opg": CofactParams("opg", 2.0, 0.0),
         "opg+ccr": CofactParams("opg", 2.0, 0.15)}
VARIANTS = {"eager": {}, "cuda-graphs": {"cuda_graphs": True}, "compile": {"compile": True}}
# Replaying the graph runs the eager kernels: only reduction order may differ. The compiled step fuses bfloat16
# ops (one rounding, 2^-8 relative, per fused op instead of per op), over 10 Euler steps of 18 layers.
TOLERANCE = {"cuda-graphs": 1e-3, "compile": 5e-2}
SOLVE_BATCHES = (1, 8, 16)
SERVE_CLIENTS = (8, 16)
# README floors (the hot path section): the full-size weights read once on an H100, a CofactVLA request.
FLOORS_MS = {"weights read once (H100)": 4.9, "a CofactVLA request": 12.0}


@dataclass
class Row:
    checkpoint: str
    measure: str  # latency | gap | ccr_share | throughput
    variant: str
    batch: int
    mode: str
    value: float | None
    unit: str
    note: str = ""


def progress(message: str) -> None:
    print(f"[gpu_check {time.strftime('%H:%M:%S')}] {message}", flush=True)


def observations(engine: CofactPI05, n: int) -> list[dict]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        obs = {k: rng.integers(0, 256, (*engine.config.image_features[k].shape[1:], 3), dtype=np.uint8)
               for k in engine.image_keys}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = "put the red cube on the plate"
        out.append(obs)
    return out


def seeded(p: CofactParams, n: int) -> list[CofactParams]:
    return [CofactParams(p.mode, p.gamma, p.beta, seed=i) for i in range(n)]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(fn, device: torch.device, repeats: int) -> float:
    fn()  # the first call of a shape compiles or captures
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def relative_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


def engine_rows(name: str, loaded, variants: list[str], repeats: int, solve_batches: tuple[int, ...]) -> list[Row]:
    """Latency per variant and mode at B = 1, each variant's gap to eager, and the eigen-solve's share."""
    rows = []
    engines = {v: CofactPI05(loaded, EngineOptions(**VARIANTS[v]).for_max_batch(16)) for v in variants}
    eager = engines["eager"]
    obs1 = observations(eager, 1)
    for v, eng in engines.items():
        for mode, p in MODES.items():
            t = time.perf_counter()
            ms = median_ms(lambda e=eng, p=p: e.predict(obs1, seeded(p, 1)), eng.device, repeats)
            rows.append(Row(name, "latency", v, 1, mode, ms, "ms"))
            progress(f"{name} {v} {mode} B=1: {ms:.1f} ms (with its first call, {time.perf_counter() - t:.1f} s)")
        if v != "eager":
            for b in (1, 8) if v == "cuda-graphs" else (1,):
                obs = observations(eager, b)
                params = seeded(MODES["opg+ccr"], b)
                gap = relative_gap(eng.predict(obs, params), eager.predict(obs, params))
                rows.append(Row(name, "gap", v, b, "opg+ccr", gap, "max|diff|/max|a|",
                                f"{'ok' if gap <= TOLERANCE[v] else 'ABOVE'} tolerance {TOLERANCE[v]:g}"))
                progress(f"{name} {v} against eager, B={b}: {gap:.2e} of max |action|")
    base = eager.ccr
    for solver in ("eigh", "eigh-cpu"):
        eager.ccr = base.overridden(solver=solver)
        for b in solve_batches:
            obs = observations(eager, b)
            prepared = eager.prepare(obs, seeded(MODES["opg+ccr"], b))
            eager.sample_actions(prepared)
            eager.profile = True
            shares, totals = [], []
            for _ in range(repeats):
                eager.sample_actions(prepared)
                total = sum(eager.timings.seconds.get(k, 0.0) for k in ("prefix", "denoise"))
                shares.append(eager.timings.seconds.get("ccr", 0.0) / total)
                totals.append(total * 1e3)
            eager.profile = False
            share, total = statistics.median(shares), statistics.median(totals)
            rows.append(Row(name, "ccr_share", f"solver {solver}", b, "opg+ccr", share, "share",
                            f"of {total:.1f} ms (prefix + denoise, profiled)"))
            progress(f"{name} eigen-solve ({solver}) at B={b}: {share:.0%} of {total:.1f} ms")
    eager.ccr = base
    return rows


def make_fullsize_command(path: Path) -> list[str]:
    return [sys.executable, "-m", "cofact_server.model.checkpoints.make_random_pi05", "--out", str(path),
            "--dtype", "bfloat16"]


def serve_command(ckpt: str | None, device: str, max_batch: int = 16) -> list[str]:
    args = ["--device", device, "--dtype", "bfloat16", "--max-batch", str(max_batch), "--max-queue", "1024"]
    if ckpt:
        args += ["--ckpt", ckpt, "--key-map", "pi05_base"]
    return args


def serve_rows(name: str, ckpt: str | None, device: str, seconds: float) -> list[Row]:
    from bench_serve import load
    from cofact_server.serving.launch import start_server

    t = time.perf_counter()
    server = start_server(*serve_command(ckpt, device), grpc=False, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL).wait_ready(600)
    progress(f"{name} server ready (loaded and warmed) in {time.perf_counter() - t:.0f} s")
    rows = []
    try:
        for clients in SERVE_CLIENTS:
            r = load(server.port, clients, seconds)
            rows.append(Row(name, "throughput", "server", clients, "opg+ccr", r["throughput_rps"], "requests/s",
                            f"p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, mean batch {r['mean_batch']:.1f}"))
            progress(f"{name} through the server, {clients} clients: {r['throughput_rps']:.1f} requests/s")
    finally:
        server.stop()
    return rows


def markdown(rows: list[Row], header: str) -> str:
    lines = [header, "", "| checkpoint | measure | variant | B | mode | value | unit | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        formats = {"share": "{:.1%}", "max|diff|/max|a|": "{:.2e}"}
        value = "not run" if r.value is None else formats.get(r.unit, "{:.1f}").format(r.value)
        lines.append(f"| {r.checkpoint} | {r.measure} | {r.variant} | {r.batch} | {r.mode} | {value} | {r.unit} | "
                     f"{r.note} |")
    lines += ["", "Floors: " + "; ".join(f"{k}: {v} ms" for k, v in FLOORS_MS.items())]
    return "\n".join(lines) + "\n"


def write(out: Path, rows: list[Row], meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check.json").write_text(json.dumps({**meta, "floors_ms": FLOORS_MS, "tolerance": TOLERANCE,
                                                    "rows": [asdict(r) for r in rows]}, indent=2))
    header = (f"GPU check on {meta['device_name']} ({meta['dtype']}, torch {meta['torch']}"
              f"{', dry run on the CPU' if meta['dry_run'] else ''})")
    (out / "gpu_check.md").write_text(markdown(rows, header))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "gpu_check")
    parser.add_argument("--fullsize", type=Path, default=ROOT / "out" / "pi05_random",
                        help="full-size random checkpoint (made there unless it exists)")
    parser.add_argument("--skip-fullsize", action="store_true")
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help=f"engine variants to time (eager always runs): {', '.join(VARIANTS)}")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--serve-seconds", type=float, default=6.0)
    parser.add_argument("--dry-run", action="store_true", help="everything up to the first CUDA call, on the CPU")
    args = parser.parse_args(argv)
    chosen = ["eager", *(v for v in VARIANTS if v != "eager" and v in args.variants.split(","))]
    unknown = set(args.variants.split(",")) - set(VARIANTS)
    if unknown:
        parser.error(f"--variants: unknown {', '.join(sorted(unknown))}; expected some of {', '.join(VARIANTS)}")
    from cofact_server.serving.cli import parser as serve_parser

    for ckpt in (None, str(args.fullsize)):  # the server command lines, checked by cofact-serve's own parser
        serve_parser().parse_args(serve_command(ckpt, "cuda"))
    if not args.dry_run and not torch.cuda.is_available():
        print("gpu_check: needs a CUDA device (torch.cuda.is_available() is False); --dry-run runs the CPU part",
              file=sys.stderr)
        return 2
    device = "cpu" if args.dry_run else "cuda"
    torch.set_num_threads(1 if args.dry_run else torch.get_num_threads())
    meta = {"dry_run": args.dry_run, "device": device, "dtype": "bfloat16", "torch": torch.__version__,
            "device_name": torch.cuda.get_device_name() if device == "cuda" else "cpu",
            "argv": sys.argv[1:] if argv is None else argv}
    t0 = time.perf_counter()
    checkpoints = [("tiny", None)] + ([] if args.skip_fullsize else [("full-size random", args.fullsize)])
    rows: list[Row] = []
    for name, path in checkpoints:
        if path is not None and args.dry_run:
            progress(f"{name}: would run {' '.join(make_fullsize_command(path))} unless {path} exists, then the "
                     "same checks as the tiny checkpoint")
            rows.append(Row(name, "latency", "eager", 1, "opg+ccr", None, "ms", "dry run: CUDA only"))
            continue
        if path is not None and not (path / "model.safetensors").exists():
            progress(f"making {path} (random weights, bfloat16) ...")
            subprocess.run(make_fullsize_command(path), check=True)
        progress(f"loading {name} ...")
        loaded = load_policy(None if path is None else str(path), device=device, dtype="bfloat16")
        variants = ["eager"] if args.dry_run else chosen
        rows += engine_rows(name, loaded, variants, 1 if args.dry_run else args.repeats,
                            (1,) if args.dry_run else SOLVE_BATCHES)
        del loaded
        if device == "cuda":
            torch.cuda.empty_cache()
            rows += serve_rows(name, None if path is None else str(path), device, args.serve_seconds)
        else:
            rows += [Row(name, "throughput", "server", c, "opg+ccr", None, "requests/s", "dry run: CUDA only")
                     for c in SERVE_CLIENTS]
        meta["seconds"] = time.perf_counter() - t0
        write(args.out, rows, meta)  # after each checkpoint: a run cut short keeps what it measured
    meta["seconds"] = time.perf_counter() - t0
    write(args.out, rows, meta)
    progress(f"done in {meta['seconds']:.0f} s: {args.out / 'gpu_check.json'}, {args.out / 'gpu_check.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
