"""The vision-override benchmark at small scale (the paper's table 3 and figure 4 in the reaching world).

Against one real cofact-serve on a trained reach checkpoint, closed loop through `cofact-client
reach`'s episode runner: success on aligned / conflict / ood / paraphrase for each intervention
(none, cfg, add, sub, opg, ccr, opg+ccr) with 95% Wilson intervals, the same with the instruction
removed (the counterfactual branch alone, CFG at gamma 0: does the model use language at all?), and the gamma and beta sweeps on conflict. Every
episode goes to a resumable log under --out; rerunning the same command picks up where it stopped.
Writes results.json, table.md, and sweeps.png.

    python bench/bench_reach.py --ckpt runs/reach/checkpoint --episodes 200 [--device cpu] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

SPLITS = ("aligned", "conflict", "ood", "paraphrase")
GAMMA, BETA = 2.0, 0.15  # the paper's table 5
# name -> (server mode, gamma, beta); "ccr" is CCR alone (no action-level guidance)
INTERVENTIONS = {
    "none": ("none", 0.0, 0.0),
    "cfg": ("cfg", GAMMA, 0.0),
    "add": ("add", GAMMA, 0.0),
    "sub": ("sub", GAMMA, 0.0),
    "opg": ("opg", GAMMA, 0.0),
    "ccr": ("none", 0.0, BETA),
    "opg+ccr": ("opg", GAMMA, BETA),
}
GAMMA_SWEEP = (0.0, 0.5, 1.0, 2.0, 3.0)
BETA_SWEEP = (0.0, 0.05, 0.1, 0.15, 0.2)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def cell(port: int, out: Path, split: str, mode: str, gamma: float, beta: float, args) -> dict:
    """Run (or resume) one cell's episodes through cofact-client reach; returns its success statistics."""
    from cofact_sim.episode_log import EpisodeLog
    from cofact_sim.reach_cli import add_arguments, run

    p = argparse.ArgumentParser()
    add_arguments(p)
    argv = ["--split", split, "--episodes", str(args.episodes), "--port", str(port), "--workers", str(args.workers),
            "--mode", mode, "--gamma", str(gamma), "--beta", str(beta), "--seed", str(args.seed), "--out", str(out)]
    ns = p.parse_args(argv)
    with open(os.devnull, "w") as quiet:  # the per-cell summary table; this script prints its own
        saved, sys.stdout = sys.stdout, quiet
        try:
            rc = run(ns)
        finally:
            sys.stdout = saved
    if rc != 0:
        raise RuntimeError(f"cofact-client reach exited {rc} for {out}")
    records = [r for r in EpisodeLog(out).records() if r["condition"] == split and r["episode"] < args.episodes]
    errors = [r for r in records if r["status"] == "error"]
    if errors:
        raise RuntimeError(f"{len(errors)} episode(s) in {out} failed: {errors[0].get('error')}")
    n, k = len(records), sum(r["success"] for r in records)
    lo, hi = wilson(k, n)
    on_dominant = sum(bool(r.get("ended_on_dominant")) for r in records)
    return {"episodes": n, "successes": k, "success": k / n, "ci95": [lo, hi], "ended_on_dominant": on_dominant / n}


def fmt(c: dict) -> str:
    return f"{100 * c['success']:.1f} [{100 * c['ci95'][0]:.0f}, {100 * c['ci95'][1]:.0f}]"


def table_markdown(results: dict) -> str:
    rows = ["| intervention | " + " | ".join(SPLITS) + " |", "|---|" + "---|" * len(SPLITS)]
    for name, per_split in results["table"].items():
        rows.append(f"| {name} | " + " | ".join(fmt(per_split[s]) for s in SPLITS) + " |")
    ni = results.get("no_instruction")
    if ni:
        rows.append("| none, instruction removed | " + " | ".join(fmt(ni[s]) for s in SPLITS) + " |")
    return "\n".join(rows)


def plot_sweeps(results: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, key, label, fixed in ((axes[0], "gamma_sweep", "gamma (OPG scale)", f"beta={BETA}"),
                                  (axes[1], "beta_sweep", "beta (CCR strength)", f"gamma={GAMMA}")):
        pts = results[key]
        xs = [p["value"] for p in pts]
        ys = [100 * p["success"] for p in pts]
        err = [[100 * (p["success"] - p["ci95"][0]) for p in pts], [100 * (p["ci95"][1] - p["success"]) for p in pts]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3)
        ax.set(xlabel=label, title=f"conflict, opg+ccr, {fixed}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (%), 95% CI")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    from cofact_server.launch import start_server

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a cofact-train-reach checkpoint")
    p.add_argument("--episodes", type=int, default=200, help="episodes per cell")
    p.add_argument("--workers", type=int, default=32, help="concurrent episodes (connections)")
    p.add_argument("--seed", type=int, default=7, help="evaluation scenes (different from training's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=2, help="server torch threads")
    p.add_argument("--max-batch", type=int, default=32)
    p.add_argument("--out", default="bench/results/reach")
    p.add_argument("--only", choices=["table", "sweeps"], default=None)
    p.add_argument("--interventions", nargs="*", default=list(INTERVENTIONS), choices=list(INTERVENTIONS))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    server = start_server("--ckpt", args.ckpt, "--device", args.device, "--threads", str(args.threads),
                          "--max-batch", str(args.max_batch), "--max-wait-ms", "5", "--max-queue", "4096",
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).wait_ready(300)
    results: dict = {"checkpoint": str(Path(args.ckpt).resolve()), "episodes_per_cell": args.episodes,
                     "device": args.device, "server_threads": args.threads, "seed": args.seed,
                     "gamma": GAMMA, "beta": BETA, "table": {}}
    t0 = time.perf_counter()
    try:
        if args.only != "sweeps":
            for name in args.interventions:
                mode, gamma, beta = INTERVENTIONS[name]
                results["table"][name] = {}
                for split in SPLITS:
                    c = cell(server.port, out / "table" / name, split, mode, gamma, beta, args)
                    results["table"][name][split] = c
                    print(f"{name:>8} {split:<10} {fmt(c)}  ({time.perf_counter() - t0:.0f} s)", flush=True)
            results["no_instruction"] = {}
            for split in SPLITS:
                # CFG at gamma 0 is the counterfactual velocity alone: the task tokens masked out of attention
                c = cell(server.port, out / "table" / "instruction_removed", split, "cfg", 0.0, 0.0, args)
                results["no_instruction"][split] = c
                print(f"{'no-instr':>8} {split:<10} {fmt(c)}", flush=True)
        if args.only != "table":
            for key, values, make in (("gamma_sweep", GAMMA_SWEEP, lambda v: ("opg", v, BETA)),
                                      ("beta_sweep", BETA_SWEEP, lambda v: ("opg", GAMMA, v))):
                results[key] = []
                for v in values:
                    mode, gamma, beta = make(v)
                    label = f"opg_g{gamma:g}_b{beta:g}"
                    c = cell(server.port, out / "sweeps" / label, "conflict", mode, gamma, beta, args)
                    results[key].append({"value": v, **c})
                    print(f"{key} {v:g}: {fmt(c)}", flush=True)
    finally:
        server.stop()
    results["wall_s"] = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    if results["table"]:
        md = table_markdown(results)
        (out / "table.md").write_text(md + "\n")
        print(md)
    if "gamma_sweep" in results:
        plot_sweeps(results, out / "sweeps.png", f"{Path(args.ckpt).name}: {args.episodes} episodes per point")
    print(f"wrote {out}/results.json ({results['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
