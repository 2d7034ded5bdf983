"""Latency of the CofactPI05 modes on one device: none, opg, ccr, opg+ccr at several batch sizes.

Prints the median of repeated runs, the ratio of each mode to plain pi0.5 (none) measured in
the same run, and the share of time spent in the CCR eigen-solve. Also times the two CCR
solvers on the checkpoint's cache shapes. Writes JSON (and a PNG plot) to --out.

    python bench/bench_model.py [--ckpt DIR] [--device cuda] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

from cofact_server import ccr
from cofact_server.checkpoint import default_device, load_policy
from cofact_server.model import CofactPI05
from cofact_server.params import CofactParams

MODES = {
    "none": CofactParams(mode="none", gamma=0.0, beta=0.0),
    "opg": CofactParams(mode="opg", gamma=2.0, beta=0.0),
    "ccr": CofactParams(mode="none", gamma=0.0, beta=0.15),
    "opg+ccr": CofactParams(mode="opg", gamma=2.0, beta=0.15),
}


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


def time_solvers(engine: CofactPI05, batch_size: int, repeats: int) -> dict[str, float]:
    """The eigen-solve alone, on matrices of the checkpoint's K/V size, batched as in a real batch."""
    cfg = engine.model.paligemma_with_expert.paligemma.config.text_config
    n = batch_size * len(engine.ccr.layers) * 2 * cfg.num_key_value_heads
    d = cfg.head_dim
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, d, d, generator=gen).to(engine.device)
    delta = a + a.transpose(-1, -2)
    out = {}
    for solver in ccr.SOLVERS:
        ccr.covariance_bias_basis(delta, top_k=engine.ccr.top_k, solver=solver)
        ts = []
        for _ in range(repeats):
            if engine.device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            ccr.covariance_bias_basis(delta, top_k=engine.ccr.top_k, solver=solver)
            if engine.device.type == "cuda":
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        out[solver] = statistics.median(ts)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", default=None, help="checkpoint (default: the bundled tiny one)")
    parser.add_argument("--device", default=default_device())
    parser.add_argument("--dtype", default=None)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--batches", default="1,4,8")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    engine = CofactPI05(load_policy(args.ckpt, device=args.device, dtype=args.dtype))
    device_name = torch.cuda.get_device_name() if engine.device.type == "cuda" else f"cpu, {args.threads} thread(s)"
    print(f"checkpoint {engine.loaded.path}  device {device_name}  dtype {next(engine.policy.parameters()).dtype}  "
          f"CCR layers {list(engine.ccr.layers)} solver {engine.ccr.solver}  median of {args.repeats}")
    rows = []
    header = f"{'batch':>5} {'mode':>8} {'ms':>9} {'x none':>7} {'ccr share':>9}"
    print(header)
    batch_sizes = [int(b) for b in args.batches.split(",")]
    for bs in batch_sizes:
        batch = engine.prepare(observations(engine, bs))
        base = None
        for name, params in MODES.items():
            sec, share = time_mode(engine, batch, params, args.repeats)
            base = sec if name == "none" else base
            rows.append({"batch": bs, "mode": name, "median_s": sec, "ratio_to_none": sec / base, "ccr_share": share})
            print(f"{bs:>5} {name:>8} {sec * 1e3:9.1f} {sec / base:7.2f} {share:9.1%}", flush=True)
    solvers = {bs: time_solvers(engine, bs, args.repeats) for bs in batch_sizes}
    for bs, times in solvers.items():
        print(f"eigen-solve alone, batch {bs}: " + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in times.items()))
    full1 = next(r for r in rows if r["batch"] == batch_sizes[0] and r["mode"] == "opg+ccr")["ratio_to_none"]
    print(f"full/none at batch {batch_sizes[0]}: {full1:.2f}  (target <= 1.8)")
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"device": device_name, "checkpoint": str(engine.loaded.path), "rows": rows,
              "solver_seconds": solvers, "argv": sys.argv[1:]}
    (args.out / "bench_model.json").write_text(json.dumps(result, indent=2))
    _plot(rows, batch_sizes, args.out / "bench_model.png", device_name)
    print(f"wrote {args.out / 'bench_model.json'} and bench_model.png")


def _plot(rows, batch_sizes, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = 0.2
    for j, mode in enumerate(MODES):
        ys = [next(r["median_s"] for r in rows if r["batch"] == b and r["mode"] == mode) * 1e3 for b in batch_sizes]
        ax.bar(np.arange(len(batch_sizes)) + (j - 1.5) * width, ys, width, label=mode)
    ax.set_xticks(range(len(batch_sizes)), [f"batch {b}" for b in batch_sizes])
    ax.set_ylabel("median latency (ms)")
    ax.set_title(f"CofactPI05 modes ({title})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
