"""The CCR eigen-solve per --ccr-solver at pi0.5's shapes: B requests x 2 layers x K/V x 1 kv-head matrices of
256 x 256 float32 (covariance differences of real-looking K/V: a small positive part beside a large negative one).

Prints, per solver and batch size, the median milliseconds of ccr.covariance_bias_basis (the whole solve, copies
included), per request, and each solver's time over the first one's, measured interleaved in one run. On the CPU
both solvers run LAPACK on the same matrices ("eigh-cpu" only adds a copy that is a no-op there), so the CPU figures
say what "eigh-cpu" costs a CUDA server's host, not which solver wins on a GPU: run it with --device cuda there
(bench/gpu_check.sh does). Writes JSON to --out.

    python bench/bench_ccr_solver.py [--device cuda] [--threads 1] [--batches 1,4,8,16]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from cofact_server.model.method import ccr

HEAD_DIM, MATRICES_PER_REQUEST = 256, 4  # pi0.5: head_dim 256; CCR at 2 layers x (K, V) x 1 kv-head


def kv_like_deltas(n: int, seed: int = 0) -> torch.Tensor:
    """n symmetric [256, 256] float32 matrices with a slowly decaying positive part (10 * 0.79^i, 30 values) beside a
    negative bulk down to -100, the shape of real K/V covariance differences."""
    gen = torch.Generator().manual_seed(seed)
    q = torch.linalg.qr(torch.randn(n, HEAD_DIM, HEAD_DIM, generator=gen, dtype=torch.float64)).Q
    positive = 10 * 0.79 ** torch.arange(30, dtype=torch.float64)
    negative = -100 * torch.rand(n, HEAD_DIM - 30, generator=gen, dtype=torch.float64) ** 2
    values = torch.cat([positive.expand(n, 30), negative], 1)
    return (q @ torch.diag_embed(values) @ q.transpose(-1, -2)).float()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_solvers(batches: list[int], device: torch.device, repeats: int, top_k: int = 16) -> list[dict]:
    """Per batch size, the median seconds of each solver's covariance_bias_basis, interleaved repeat by repeat."""
    rows = []
    for b in batches:
        delta = kv_like_deltas(b * MATRICES_PER_REQUEST).to(device)
        times: dict[str, list[float]] = {name: [] for name in ccr.SOLVERS}
        for name in ccr.SOLVERS:  # warm-up: lazy library init
            ccr.covariance_bias_basis(delta, top_k=top_k, solver=name)
        for _ in range(repeats):
            for name in ccr.SOLVERS:
                _sync(device)
                t0 = time.perf_counter()
                ccr.covariance_bias_basis(delta, top_k=top_k, solver=name)
                _sync(device)
                times[name].append(time.perf_counter() - t0)
        rows.append({"batch": b, "matrices": b * MATRICES_PER_REQUEST,
                     **{name: statistics.median(ts) for name, ts in times.items()}})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--batches", default="1,4,8,16")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batches = [int(x) for x in args.batches.split(",")]
    load = os.getloadavg()
    names = list(ccr.SOLVERS)
    print(f"CCR eigen-solve at d = {HEAD_DIM}, {MATRICES_PER_REQUEST} matrices per request: device {device}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} torch thread(s), {os.cpu_count()} CPUs, "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, median of {args.repeats}")
    print(f"{'batch':>5} {'matrices':>8} " + " ".join(f"{n + ' ms':>13} {'per req':>8}" for n in names)
          + "".join(f" {n + '/' + names[0]:>16}" for n in names[1:]))
    rows = time_solvers(batches, device, args.repeats)
    for r in rows:
        print(f"{r['batch']:>5} {r['matrices']:>8} "
              + " ".join(f"{r[n] * 1e3:13.1f} {r[n] * 1e3 / r['batch']:8.1f}" for n in names)
              + "".join(f" {r[n] / r[names[0]]:15.2f}x" for n in names[1:]), flush=True)
    result = {"device": str(device), "threads": torch.get_num_threads(), "load_average": load,
              "torch": torch.__version__, "rows": rows, "argv": sys.argv[1:] if argv is None else argv}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"bench_ccr_solver_{device.type}.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
