"""The CCR eigen-solve per --ccr-solver at pi0.5's shapes: B requests x 2 layers x K/V x 1 kv-head matrices of
256 x 256 float32 (covariance differences of real-looking K/V: a small positive part beside a large negative one).

Prints, per solver and batch size, the median milliseconds of ccr.covariance_bias_basis (the whole solve, copies
included), per request, each solver's time over the first one's (measured interleaved in one run), and the largest
distance (spectral norm) between its kept subspace's projector U U^T and eigh's. Then, on the tiny model with
pi0.5's head_dim of 256 (random weights), the distance between the opg+ccr actions each solver gives
(max |a - a_eigh| / max |a_eigh|). On the CPU
"eigh" and "eigh-cpu" run the same LAPACK call ("eigh-cpu" only adds a copy that is a no-op there); "eigh-threads"
splits the batch over the host's cores. On a GPU run it with --device cuda (bench/gpu_check.sh does). Writes JSON to
--out.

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

from cofact_server.model.method import ccr  # noqa: E402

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


def projector_distance(basis: torch.Tensor, reference: torch.Tensor) -> float:
    """The largest spectral-norm distance between the projectors onto two kept subspaces ([..., d, k] bases with
    zero columns for directions not kept)."""
    p, q = (b.double() @ b.double().transpose(-1, -2) for b in (basis, reference))
    return float(torch.linalg.matrix_norm(p - q, ord=2).max())


def wide_head_checkpoint(out: Path) -> Path:
    """The tiny checkpoint's model with pi0.5's head_dim of 256 (CCR's matrices at their real size, 16 directions
    kept), random weights."""
    import copy

    from cofact_server.model.checkpoints.loading import save_checkpoint
    from cofact_server.model.checkpoints.make_tiny import TINY_DIMENSIONS, identity_quantile_stats, tiny_config
    from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
    from cofact_server.model.lerobot_type.processor_cofact_pi05 import make_processors
    from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer

    torch.manual_seed(0)
    config = tiny_config()
    dims = copy.deepcopy(TINY_DIMENSIONS)
    dims["vlm"]["head_dim"] = dims["expert"]["head_dim"] = HEAD_DIM
    config.model_dimensions = dims
    config.__post_init__()
    tokenizer = build_tokenizer(dims["vocab_size"])
    pre, post = make_processors(config, identity_quantile_stats(), tokenizer)
    return save_checkpoint(CofactPI05Policy(config), pre, post, tokenizer, out)


def action_distances(device: str, batch: int = 8) -> dict[str, float]:
    """max |a - a_eigh| / max |a_eigh| of opg+ccr actions per solver, on the tiny model with head_dim 256."""
    import tempfile

    from cofact_lab.bf16_gap import observations, relative_gap
    from cofact_server.model.checkpoints.loading import load_policy
    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_server.model.params import CofactParams

    ckpt = wide_head_checkpoint(Path(tempfile.mkdtemp(prefix="ccr_head256_")) / "ckpt")
    engine = CofactPI05(load_policy(str(ckpt), device=device, dtype="float32"))
    print(f"action distance on {ckpt} (head_dim {HEAD_DIM}; CCR {engine.ccr.describe()})")
    obs, params = observations(engine, batch), [CofactParams("opg", 2.0, 0.15, seed=i) for i in range(batch)]
    base, actions = engine.ccr, {}
    for name in ccr.SOLVERS:
        engine.ccr = base.overridden(solver=name)
        actions[name] = engine.predict(obs, params)
    return {name: relative_gap(a, actions["eigh"]) for name, a in actions.items()}


def time_solvers(batches: list[int], device: torch.device, repeats: int, top_k: int = 16) -> list[dict]:
    """Per batch size, the median seconds of each solver's covariance_bias_basis, interleaved repeat by repeat, and
    each solver's projector distance to eigh's."""
    rows = []
    for b in batches:
        delta = kv_like_deltas(b * MATRICES_PER_REQUEST).to(device)
        times: dict[str, list[float]] = {name: [] for name in ccr.SOLVERS}
        bases = {name: ccr.covariance_bias_basis(delta, top_k=top_k, solver=name) for name in ccr.SOLVERS}
        for _ in range(repeats):
            for name in ccr.SOLVERS:
                _sync(device)
                t0 = time.perf_counter()
                ccr.covariance_bias_basis(delta, top_k=top_k, solver=name)
                _sync(device)
                times[name].append(time.perf_counter() - t0)
        rows.append({"batch": b, "matrices": b * MATRICES_PER_REQUEST,
                     **{name: statistics.median(ts) for name, ts in times.items()},
                     "projector_distance": {name: projector_distance(u, bases["eigh"]) for name, u in bases.items()}})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--batches", default="1,4,8,16")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    parser.add_argument("--skip-actions", action="store_true", help="no action comparison on the tiny checkpoint")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batches = [int(x) for x in args.batches.split(",")]
    load = os.getloadavg()
    names = list(ccr.SOLVERS)
    print(f"CCR eigen-solve at d = {HEAD_DIM}, {MATRICES_PER_REQUEST} matrices per request: device {device}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} torch thread(s), {os.cpu_count()} CPUs "
          f"({ccr.host_workers()} eigh-threads workers), "
          f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, median of {args.repeats}")
    print(f"{'batch':>5} {'matrices':>8} " + " ".join(f"{n + ' ms':>17} {'per req':>8}" for n in names)
          + "".join(f" {n + '/' + names[0]:>20}" for n in names[1:])
          + "".join(f" {'|P-P_eigh| ' + n:>23}" for n in names[1:]))
    rows = time_solvers(batches, device, args.repeats)
    for r in rows:
        print(f"{r['batch']:>5} {r['matrices']:>8} "
              + " ".join(f"{r[n] * 1e3:17.1f} {r[n] * 1e3 / r['batch']:8.1f}" for n in names)
              + "".join(f" {r[n] / r[names[0]]:19.2f}x" for n in names[1:])
              + "".join(f" {r['projector_distance'][n]:23.1e}" for n in names[1:]), flush=True)
    actions = action_distances(args.device) if not args.skip_actions else {}
    if actions:
        print("tiny model at head_dim 256, opg+ccr at B = 8, max |a - a_eigh| / max |a_eigh|: "
              + ", ".join(f"{n} {d:.1e}" for n, d in actions.items()))
    result = {"device": str(device), "threads": torch.get_num_threads(), "host_workers": ccr.host_workers(),
              "load_average": load, "torch": torch.__version__, "rows": rows, "action_distance": actions,
              "argv": sys.argv[1:] if argv is None else argv}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"bench_ccr_solver_{device.type}.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
