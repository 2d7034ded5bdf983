"""The vision-override benchmark at small scale (the paper's table 3 and figure 4 in the reaching world).

First the calibration: the word-swap probe of the model and of the control (a model trained without the
confounder), then the control's own success with and without the instruction. A control below the bar
(probe, aligned and conflict success all >= 80%) stops the benchmark before any guidance figure, unless
--allow-uncalibrated, and then every output says so.

Then, against one real cofact-serve on the model, closed loop through `cofact-client reach`'s episode
runner: success on aligned / conflict / ood / paraphrase for each intervention (none, cfg, add, sub, opg,
ccr, opg+ccr) and with the instruction removed (the counterfactual branch alone: CFG at gamma 0), and the
gamma and beta sweeps on conflict. Every intervention runs the same episodes with the same per-request
noise seeds, so each is compared with `none` episode by episode: the paired difference with a bootstrap
95% interval, and McNemar's exact test. Every episode goes to a resumable log under --out.
Writes results.json, table.md and sweeps.png.

    python bench/bench_reach.py --ckpt reach --control reach-control --episodes 200 --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from cofact_client.vocabulary import DEFAULT_BETA, DEFAULT_GAMMA

SPLITS = ("aligned", "conflict", "ood", "paraphrase")
GAMMA, BETA = DEFAULT_GAMMA, DEFAULT_BETA  # the paper's table 5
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
# CFG at gamma 0 is the counterfactual velocity alone: the task tokens masked out of attention
INSTRUCTION_REMOVED = ("cfg", 0.0, 0.0)
GAMMA_SWEEP = (0.0, 0.5, 1.0, 2.0, 3.0)
BETA_SWEEP = (0.0, 0.05, 0.1, 0.15, 0.2)
CALIBRATION_BAR = 0.8


def reach_records(port: int, out: Path, split: str, episodes: int, flags: list[str]) -> list[dict]:
    """Run (or resume) one cell's episodes through cofact-client reach (its own summary silenced); its records.
    Raises RuntimeError when the client fails or an episode ended in an error."""
    from cofact_sim.evaluation import add_evaluation_arguments
    from cofact_sim.evaluation import run as evaluate
    from cofact_sim.reach_env import ReachEnvironment

    p = argparse.ArgumentParser()
    add_evaluation_arguments(p, ReachEnvironment)
    # an episode that ended in an error (a timeout on a loaded machine) is no result: a resumed cell runs it again
    ns = p.parse_args(["--split", split, "--episodes", str(episodes), "--port", str(port), "--out", str(out),
                       "--retry-errors", *flags])
    with open(os.devnull, "w") as quiet:  # the per-cell summary table; this script prints its own
        saved, sys.stdout = sys.stdout, quiet
        try:
            rc = evaluate(ns, ReachEnvironment)
        finally:
            sys.stdout = saved
    if rc != 0:
        raise RuntimeError(f"cofact-client reach exited {rc} for {out}")
    return finished_records(out, lambda r: r["condition"] == split and r["episode"] < episodes)


def finished_records(out: Path, keep=lambda r: True) -> list[dict]:
    """A cell's episode records (the last of each episode, those `keep` accepts); RuntimeError if any ended in an
    error, which is no result."""
    from cofact_sim.episode_log import EpisodeLog

    records = [r for r in EpisodeLog(out).latest() if keep(r)]
    errors = [r for r in records if r["status"] == "error"]
    if errors:
        raise RuntimeError(f"{len(errors)} episode(s) in {out} failed: {errors[0].get('error')}")
    return records


def cell(port: int, out: Path, split: str, mode: str, gamma: float, beta: float, args) -> dict:
    """Run (or resume) one cell's episodes through cofact-client reach; returns its statistics and outcomes."""
    from cofact_client.paired_stats import wilson

    records = reach_records(port, out, split, args.episodes,
                            ["--workers", str(args.workers), "--mode", mode, "--gamma", str(gamma), "--beta", str(beta),
                             "--seed", str(args.seed)])
    n, k = len(records), sum(r["success"] for r in records)
    on_dominant = sum(bool(r.get("ended_on_dominant")) for r in records)
    return {"episodes": n, "successes": k, "success": k / n, "ci95": list(wilson(k, n)),
            "ended_on_dominant": on_dominant / n,
            "outcomes": {str(r["episode"]): bool(r["success"]) for r in records}}


def paired_against(base: dict, other: dict) -> dict:
    from cofact_client.paired_stats import paired_difference

    d = paired_difference({int(k): v for k, v in base["outcomes"].items()},
                          {int(k): v for k, v in other["outcomes"].items()})
    return {"difference": d.difference, "ci95": list(d.ci95), "only_none": d.only_a, "only_this": d.only_b,
            "p_value": d.p_value, "significant": d.significant}


def fmt(c: dict) -> str:
    return f"{100 * c['success']:.1f} [{100 * c['ci95'][0]:.0f}, {100 * c['ci95'][1]:.0f}]"


def fmt_paired(p: dict | None) -> str:
    if p is None:
        return ""
    star = "*" if p["significant"] else ""
    return f" ({100 * p['difference']:+.1f}{star}, p={p['p_value']:.2g})"


def table_markdown(results: dict) -> str:
    """The intervention table: success [95% CI] and, against none, the paired difference (* p < 0.05)."""
    splits = [s for s in SPLITS if s in results["table"].get("none", {})]
    rows = ["| intervention | " + " | ".join(splits) + " |", "|---|" + "---|" * len(splits)]
    for name, per_split in results["table"].items():
        rows.append(f"| {name} | " + " | ".join(fmt(per_split[s]) + fmt_paired(per_split[s].get("vs_none"))
                                              for s in splits) + " |")
    ni = results.get("no_instruction")
    if ni:
        rows.append("| none, instruction removed | " + " | ".join(fmt(ni[s]) + fmt_paired(ni[s].get("vs_none"))
                                                               for s in splits) + " |")
    return "\n".join(rows)


def plot_sweeps(results: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    none = results.get("table", {}).get("none", {}).get("conflict")
    for ax, key, label, fixed in ((axes[0], "gamma_sweep", "gamma (OPG scale)", f"beta={BETA}"),
                                  (axes[1], "beta_sweep", "beta (CCR strength)", f"gamma={GAMMA}")):
        pts = results[key]
        xs = [p["value"] for p in pts]
        ys = [100 * p["success"] for p in pts]
        err = [[100 * (p["success"] - p["ci95"][0]) for p in pts], [100 * (p["ci95"][1] - p["success"]) for p in pts]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label="opg+ccr")
        if none:
            ax.axhline(100 * none["success"], color="grey", ls="--", lw=1, label="none")
        ax.set(xlabel=label, title=f"conflict, {fixed}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (%), 95% Wilson CI")
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def serve(ckpt: str, args, *extra: str):
    from cofact_server.serving.launch import start_server

    return start_server("--ckpt", ckpt, "--device", args.device, "--threads", str(args.threads),
                        "--max-batch", str(args.max_batch), "--max-wait-ms", "5", "--max-queue", "4096", *extra,
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).wait_ready(args.ready_timeout)


def calibrate(args, out: Path) -> dict:
    """The control's probe and its success with and without the instruction (aligned and conflict)."""
    from cofact_lab.reach_probe import probe_checkpoint

    probe = probe_checkpoint(args.control, scenes=args.probe_scenes)
    print(f"control {args.control}: {probe.line()}", flush=True)
    server = serve(args.control, args)
    control = f"control_{model_name(args.control)}"
    calib: dict = {"checkpoint": args.control, "probe": vars(probe), "none": {}, "no_instruction": {}}
    try:
        at = argparse.Namespace(**{**vars(args), "episodes": args.control_episodes or args.episodes})
        for split in ("aligned", "conflict"):
            calib["none"][split] = cell(server.port, out / control / "none", split, "none", 0.0, 0.0, at)
            calib["no_instruction"][split] = cell(server.port, out / control / "instruction_removed", split,
                                                  *INSTRUCTION_REMOVED, at)
            print(f"control {split}: {fmt(calib['none'][split])}, instruction removed "
                  f"{fmt(calib['no_instruction'][split])}", flush=True)
    finally:
        server.stop()
    below = [f"probe {100 * probe.swap_changes_pick:.1f}%"] if probe.swap_changes_pick < CALIBRATION_BAR else []
    below += [f"{s} {100 * c['success']:.1f}%" for s, c in calib["none"].items() if c["success"] < CALIBRATION_BAR]
    calib["passed"] = not below
    calib["below_bar"] = below
    return calib


def evaluate(args, out: Path, results: dict) -> None:
    """The intervention table and the sweeps on the model, every cell paired with `none`."""
    t0 = time.perf_counter()
    server = serve(args.ckpt, args, *args.server_arg)
    try:
        if args.only != "sweeps":
            for name in ["none"] + [n for n in args.interventions if n != "none"]:
                results["table"][name] = {}
                for split in args.splits:
                    c = cell(server.port, out / "table" / name, split, *INTERVENTIONS[name], args)
                    if name != "none":
                        c["vs_none"] = paired_against(results["table"]["none"][split], c)
                    results["table"][name][split] = c
                    print(f"{name:>8} {split:<10} {fmt(c)}{fmt_paired(c.get('vs_none'))}  "
                          f"({time.perf_counter() - t0:.0f} s)", flush=True)
            results["no_instruction"] = {}
            for split in [] if args.skip_instruction_removed else args.splits:
                c = cell(server.port, out / "table" / "instruction_removed", split, *INSTRUCTION_REMOVED, args)
                c["vs_none"] = paired_against(results["table"]["none"][split], c)
                results["no_instruction"][split] = c
                print(f"{'no-instr':>8} {split:<10} {fmt(c)}{fmt_paired(c['vs_none'])}", flush=True)
        if args.only != "table":
            none = cell(server.port, out / "table" / "none", "conflict", *INTERVENTIONS["none"], args)
            for key, values, make in (("gamma_sweep", GAMMA_SWEEP, lambda v: ("opg", v, BETA)),
                                      ("beta_sweep", BETA_SWEEP, lambda v: ("opg", GAMMA, v))):
                results[key] = []
                for v in values:
                    mode, gamma, beta = make(v)
                    # a point with a table row's exact settings is that row's episodes (the same seeds)
                    same = [n for n, setting in INTERVENTIONS.items() if setting == (mode, gamma, beta)]
                    log = out / "table" / same[0] if same else out / "sweeps" / f"opg_g{gamma:g}_b{beta:g}"
                    c = cell(server.port, log, "conflict", mode, gamma, beta, args)
                    c["vs_none"] = paired_against(none, c)
                    results[key].append({"value": v, **c})
                    print(f"{key} {v:g}: {fmt(c)}{fmt_paired(c['vs_none'])}", flush=True)
    finally:
        server.stop()


def model_name(ckpt: str) -> str:
    """runs/NAME/checkpoint -> NAME; other paths and bundled names -> their last part."""
    path = Path(ckpt)
    return path.parent.name if path.name == "checkpoint" and path.parent.name else path.name


def main(argv: list[str] | None = None) -> int:
    from cofact_lab.reach_probe import probe_checkpoint

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="a cofact-train-reach checkpoint (or a bundled name)")
    p.add_argument("--control", default="reach-control",
                   help="the model trained without the confounder that calibrates the benchmark")
    p.add_argument("--episodes", type=int, default=200, help="episodes per cell")
    p.add_argument("--control-episodes", type=int, default=None,
                   help="episodes per calibration cell (default: --episodes)")
    p.add_argument("--workers", type=int, default=32, help="concurrent episodes (connections)")
    p.add_argument("--seed", type=int, default=7, help="evaluation scenes and noise (different from training's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="server torch threads")
    p.add_argument("--max-batch", type=int, default=32)
    p.add_argument("--ready-timeout", type=float, default=300, help="seconds a server may take to start")
    p.add_argument("--out", default="bench/results/reach",
                   help="OUT/control_CONTROL/ and OUT/NAME/ hold the episode logs")
    p.add_argument("--name", default=None, help="the model's folder under --out (default: from --ckpt)")
    p.add_argument("--only", choices=["table", "sweeps"], default=None)
    p.add_argument("--probe-only", action="store_true", help="print the word-swap probes and stop")
    p.add_argument("--probe-scenes", type=int, default=50, help="conflict scenes of the probe (x 4 noise seeds)")
    p.add_argument("--allow-uncalibrated", action="store_true",
                   help="run the guidance table even when the control is below the bar (flagged everywhere)")
    p.add_argument("--server-arg", action="append", default=[],
                   help="a cofact-serve flag for the model's server, e.g. --server-arg=--ccr-placement=cache")
    p.add_argument("--skip-instruction-removed", action="store_true",
                   help="leave out the model's instruction-removed row (the control's is always run)")
    p.add_argument("--splits", nargs="*", default=list(SPLITS), choices=SPLITS, help="the table's splits")
    p.add_argument("--interventions", nargs="*", default=list(INTERVENTIONS), choices=list(INTERVENTIONS))
    args = p.parse_args(argv)
    root = Path(args.out)
    out = root / (args.name or model_name(args.ckpt))  # the control's cells live beside, shared by every model
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    probe = probe_checkpoint(args.ckpt, scenes=args.probe_scenes)
    print(f"model {args.ckpt}: {probe.line()}", flush=True)
    if args.probe_only:
        print(f"control {args.control}: {probe_checkpoint(args.control, scenes=args.probe_scenes).line()}")
        return 0
    results: dict = {"checkpoint": args.ckpt, "server_args": args.server_arg, "episodes_per_cell": args.episodes,
                     "device": args.device, "server_threads": args.threads, "seed": args.seed,
                     "gamma": GAMMA, "beta": BETA,
                     "probe": vars(probe), "calibration": calibrate(args, root), "table": {}}
    calib = results["calibration"]
    if not calib["passed"]:
        print(f"\n*** CONTROL BELOW THE {CALIBRATION_BAR:.0%} BAR ({', '.join(calib['below_bar'])}): "
              "this benchmark cannot test the method ***\n", flush=True)
        if not args.allow_uncalibrated:
            (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
            return 2
    evaluate(args, out, results)
    results["wall_s"] = time.perf_counter() - t0
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    if results["table"]:
        md = table_markdown(results)
        if not calib["passed"]:
            md = f"**Control below the bar ({', '.join(calib['below_bar'])}): not a test of the method.**\n\n" + md
        (out / "table.md").write_text(md + "\n")
        print(md)
    if "gamma_sweep" in results:
        plot_sweeps(results, out / "sweeps.png", f"{args.ckpt}: {args.episodes} episodes per point, paired seeds")
    print(f"wrote {out}/results.json ({results['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
