"""Real-time chunking under inference delay, in the reaching world and on the fake PiPer.

Reach: one cofact-serve on the checkpoint (`--ckpt reach`), closed loop through `cofact-client reach`'s
episode runner with `--simulated-delay-steps D` (the current chunk runs D more steps while the next is
computed; the new chunk takes over at its action D). For D in --delays, four variants:

    naive        no RTC inputs: the broker jumps to the new chunk (mode none, beta 0)
    rtc          --rtc: the new chunk is denoised to continue the old one's leftover (mode none, beta 0)
    opg+ccr      naive switching with the paper's defaults (mode opg, gamma 2, beta 0.15): the control
                 that separates what RTC does to opg+ccr from what opg+ccr does at this replan_steps
    rtc+opg+ccr  --rtc with the paper's defaults

Every cell has the same replan_steps (chunks of 10 cover replan_steps + 2D up to D = 4 at replan 2),
the same episodes and the same per-request noise seeds, so at one D the variants differ only in what
is sent: the figures are paired episode by episode. Per cell: success (Wilson 95%), the mean seam
discontinuity and the mean jerk (cofact_client.runtime.smoothness: per episode, then the mean over
episodes with a t 95% interval); against naive at the same D (and rtc+opg+ccr against opg+ccr) the
paired differences (success: bootstrap over episodes and McNemar; seam and jerk: the mean
per-episode difference, bootstrap 95%).

--diagnose D adds, at that D, opg and ccr alone with and without RTC (opg, rtc+opg, rtc+ccr), to
tell which half of opg+ccr a change under RTC comes from, and rtc and rtc+opg with --rtc-horizon
--replan-steps (rtc_h, rtc+opg_h: only the new chunk's first max(D, replan_steps) actions are guided
instead of the whole overlap).

LIBERO (--libero-episodes N): `cofact-client libero` (real robosuite scenes, headless) against cofact-serve on the
bundled tiny checkpoint, naive and rtc with mode none, opg and rtc+opg at gamma 2 (the default --rtc-horizon),
at each of --libero-delays, the same tasks, initial states and noise seeds in every cell: the seams and jerk of
the executed end-effector and gripper actions, paired episode by episode. The tiny checkpoint's weights are
random, so success is not the point here; what RTC does to the executed actions is.

PiPer: `cofact-client piper --fake-arm --fake-cameras` against cofact-serve on the bundled tiny
checkpoint at 10 Hz, without and with --rtc, --piper-runs each, interleaved (so both see the same load):
the seam discontinuity of the joint targets, the jerk, the safety layer's limited commands, and the
round trip the delay was estimated from.

Writes --json (default docs/rtc_reach.json) and --plot (docs/rtc_reach.png), prints markdown tables.
Episode logs go under --out and resume.

    python bench/bench_rtc.py --episodes 120 --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

from cofact_client.vocabulary import DEFAULT_BETA, DEFAULT_GAMMA
from cofact_lab.reach_benchmark import finished_records, reach_records

GAMMA, BETA = DEFAULT_GAMMA, DEFAULT_BETA  # the paper's defaults
# name -> (mode, gamma, beta, rtc)
VARIANTS = {
    "naive": ("none", 0.0, 0.0, False),
    "rtc": ("none", 0.0, 0.0, True),
    "opg+ccr": ("opg", GAMMA, BETA, False),
    "rtc+opg+ccr": ("opg", GAMMA, BETA, True),
}
# --diagnose: each half of opg+ccr, with and without RTC
DIAGNOSTIC = {
    "opg": ("opg", GAMMA, 0.0, False),
    "rtc+opg": ("opg", GAMMA, 0.0, True),
    "rtc+ccr": ("none", 0.0, BETA, True),
    "rtc_h": ("none", 0.0, 0.0, True),
    "rtc+opg_h": ("opg", GAMMA, 0.0, True),
}
SHORT_HORIZON = ("rtc_h", "rtc+opg_h")  # --rtc-horizon replan_steps
METRICS = ("seam_mean", "jerk_mean")


# ------------------------------------------------------------------ statistics
def mean_ci(values: list[float]) -> dict:
    """Mean with a t 95% interval (over episodes)."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None], np.float64)
    if len(x) == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    if len(x) == 1:
        return {"mean": float(x[0]), "ci95": [float(x[0]), float(x[0])], "n": 1}
    half = float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return {"mean": float(x.mean()), "ci95": [float(x.mean() - half), float(x.mean() + half)], "n": int(len(x))}


def paired_mean_difference(a: dict[int, float], b: dict[int, float], resamples: int = 2000, seed: int = 0) -> dict:
    """b - a over the episodes both measured: the mean per-episode difference, bootstrap 95% over episodes."""
    shared = sorted(e for e in set(a) & set(b) if a[e] is not None and b[e] is not None)
    if not shared:
        return {"difference": None, "ci95": [None, None], "episodes": 0}
    x = np.array([b[e] - a[e] for e in shared], np.float64)
    boot = x[np.random.default_rng(seed).integers(0, len(x), (resamples, len(x)))].mean(axis=1)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"difference": float(x.mean()), "ci95": [float(lo), float(hi)], "episodes": len(shared),
            "relative": float(x.mean() / np.mean([a[e] for e in shared])) if np.mean([a[e] for e in shared]) else None}


def paired_success(a: dict[int, bool], b: dict[int, bool]) -> dict:
    from cofact_client.paired_stats import paired_difference

    d = paired_difference(a, b)
    return {"difference": d.difference, "ci95": list(d.ci95), "only_naive": d.only_a, "only_this": d.only_b,
            "p_value": d.p_value}


# ------------------------------------------------------------------ the reach cells
def variant_flags(variant: str, delay: int, replan_steps: int) -> list[str]:
    """A variant's client flags at inference delay `delay`."""
    mode, gamma, beta, rtc = {**VARIANTS, **DIAGNOSTIC}[variant]
    flags = ["--mode", mode, "--gamma", str(gamma), "--beta", str(beta), "--replan-steps", str(replan_steps),
             "--simulated-delay-steps", str(delay)]
    flags += ["--rtc"] if rtc else []
    return flags + (["--rtc-horizon", str(replan_steps)] if variant in SHORT_HORIZON else [])


def cell_figures(records: list[dict], delay: int, variant: str, replan_steps: int, key=lambda r: r["episode"]) -> dict:
    """One cell's statistics and per-episode figures (keyed by `key`, which pairs episodes across cells)."""
    from cofact_client.paired_stats import wilson

    mode, gamma, beta, rtc = {**VARIANTS, **DIAGNOSTIC}[variant]
    n, k = len(records), sum(r["success"] for r in records)
    cell = {"delay": delay, "variant": variant, "mode": mode, "gamma": gamma, "beta": beta, "rtc": rtc,
            "rtc_horizon": replan_steps if variant in SHORT_HORIZON else ("default" if rtc else None),
            "episodes": n, "successes": k, "success": k / n, "success_ci95": list(wilson(k, n)),
            "seams_per_episode": float(np.mean([r["seams"] for r in records])),
            "outcomes": {str(key(r)): bool(r["success"]) for r in records}}
    for m in (*METRICS, "seam_max", "step_mean"):
        cell[m] = mean_ci([r.get(m) for r in records])
        cell[f"{m}_per_episode"] = {str(key(r)): r.get(m) for r in records}
    return cell


def reach_cell(port: int, out: Path, delay: int, variant: str, args) -> dict:
    """Run (or resume) one cell through cofact-client reach; its statistics and per-episode figures."""
    flags = ["--workers", str(args.workers), "--seed", str(args.seed),
             *variant_flags(variant, delay, args.replan_steps)]
    records = reach_records(port, out, args.split, args.episodes, flags)
    return cell_figures(records, delay, variant, args.replan_steps)


def compare(naive: dict, other: dict) -> dict:
    return {"success": paired_success(naive["outcomes"], other["outcomes"]),
            **{m: paired_mean_difference(naive[f"{m}_per_episode"], other[f"{m}_per_episode"]) for m in METRICS}}


def serve(ckpt: str, args):
    from cofact_server.serving.launch import start_server

    return start_server("--ckpt", ckpt, "--device", args.device, "--threads", str(args.threads),
                        "--max-batch", "8", "--max-wait-ms", "2", stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL).wait_ready(300)


def run_reach(args, results: dict) -> None:
    out = Path(args.out) / "reach"
    server = serve(args.ckpt, args)
    t0 = time.perf_counter()
    try:
        for delay in args.delays:
            row = results["reach"].setdefault(str(delay), {})
            for variant in VARIANTS:
                c = reach_cell(server.port, out / f"d{delay}" / variant, delay, variant, args)
                if variant != "naive":
                    c["vs_naive"] = compare(row["naive"], c)
                if variant == "rtc+opg+ccr":
                    c["vs_opg+ccr"] = compare(row["opg+ccr"], c)
                row[variant] = c
                print(f"D={delay} {variant:<12} success {fmt_rate(c)}  seam {fmt_mean(c['seam_mean'])}  "
                      f"jerk {fmt_mean(c['jerk_mean'])}  ({time.perf_counter() - t0:.0f} s, load "
                      f"{os.getloadavg()[0]:.1f})", flush=True)
        for delay in args.diagnose:
            row, diag = results["reach"][str(delay)], results.setdefault("diagnosis", {}).setdefault(str(delay), {})
            for variant in DIAGNOSTIC:
                c = reach_cell(server.port, out / f"d{delay}" / variant, delay, variant, args)
                c["vs_naive"] = compare(row["naive"], c)
                if variant in ("rtc+opg", "rtc+opg_h"):
                    c["vs_opg"] = compare(diag["opg"], c)
                diag[variant] = c
                print(f"D={delay} {variant:<12} success {fmt_rate(c)}  seam {fmt_mean(c['seam_mean'])}  "
                      f"jerk {fmt_mean(c['jerk_mean'])}  ({time.perf_counter() - t0:.0f} s)", flush=True)
    finally:
        server.stop()
    results["reach_s"] = time.perf_counter() - t0


# ------------------------------------------------------------------ LIBERO
LIBERO_VARIANTS = ("naive", "rtc", "opg", "rtc+opg")


def libero_cell(port: int, out: Path, delay: int, variant: str, args) -> dict:
    """Run (or resume) one cell through `cofact-client libero` (its own process: LIBERO's MuJoCo set-up is per
    process); its statistics and per-episode figures, keyed task:episode."""
    cmd = [sys.executable, "-m", "cofact_client.cli", "libero", "--suite", args.libero_suite, "--tasks",
           args.libero_tasks, "--episodes", str(args.libero_episodes), "--max-steps", str(args.libero_max_steps),
           "--workers", str(args.libero_workers), "--seed", str(args.seed), "--port", str(port), "--out", str(out),
           "--retry-errors", *variant_flags(variant, delay, args.libero_replan_steps)]
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"cofact-client libero exited {done.returncode} for {out}: {done.stderr.strip()[-400:]}")
    return cell_figures(finished_records(out), delay, variant, args.libero_replan_steps,
                        key=lambda r: f"{r['task_id']}:{r['episode']}")


def run_libero(args, results: dict) -> None:
    server = serve("tiny", args)
    t0 = time.perf_counter()
    cells: dict[str, dict] = {}
    try:
        for delay in args.libero_delays:
            row = cells.setdefault(str(delay), {})
            for variant in LIBERO_VARIANTS:
                c = libero_cell(server.port, Path(args.out) / "libero" / f"d{delay}" / variant, delay, variant, args)
                base = {"rtc": "naive", "rtc+opg": "opg"}.get(variant)
                if base:
                    c[f"vs_{base}"] = compare(row[base], c)
                row[variant] = c
                print(f"libero D={delay} {variant:<8} seam {fmt_mean(c['seam_mean'])}  jerk {fmt_mean(c['jerk_mean'])}"
                      f"  success {fmt_rate(c)}  ({time.perf_counter() - t0:.0f} s, load {os.getloadavg()[0]:.1f})",
                      flush=True)
    finally:
        server.stop()
    results["libero"] = {"cells": cells, "suite": args.libero_suite, "tasks": args.libero_tasks,
                         "episodes_per_task": args.libero_episodes, "max_steps": args.libero_max_steps,
                         "replan_steps": args.libero_replan_steps, "checkpoint": "tiny",
                         "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------ the fake PiPer
def piper_run(port: int, rtc: bool, args, out: Path) -> dict:
    from cofact_piper import piper_cli

    p = argparse.ArgumentParser()
    piper_cli.add_arguments(p)
    argv = ["--task", "IV", "--port", str(port), "--fake-arm", "--fake-cameras", "--can",
            f"vcan-{uuid.uuid4().hex[:8]}", "--max-steps", str(args.piper_steps), "--hz", "10",
            "--replan-steps", str(args.piper_replan_steps), "--record", str(out)]
    ns = p.parse_args(argv + (["--rtc"] if rtc else []))
    with open(os.devnull, "w") as quiet:
        saved, sys.stdout = sys.stdout, quiet
        try:
            rc = piper_cli.run(ns)
        finally:
            sys.stdout = saved
    if rc != 0:
        raise RuntimeError(f"cofact-client piper exited {rc}")
    return json.loads((out / "report.json").read_text())


def run_piper(args, results: dict) -> None:
    server = serve("tiny", args)
    t0 = time.perf_counter()
    runs: dict[str, list[dict]] = {"naive": [], "rtc": []}
    try:
        for i in range(args.piper_runs):
            for name in ("naive", "rtc"):  # interleaved: run i of both under the same load
                r = piper_run(server.port, name == "rtc", args, Path(args.out) / "piper" / f"{name}_{i}")
                runs[name].append(r)
                print(f"piper {name:<5} run {i}: seam {r['seam_mean']:.4f} rad (max {r['seam_max']:.4f}), limited "
                      f"{r['limited_commands']}/{r['policy_commands']}, latency {r['latency_ms_mean']:.0f} ms "
                      f"({r['delay_steps_mean']:.2f} steps)  ({time.perf_counter() - t0:.0f} s)", flush=True)
    finally:
        server.stop()
    keys = ("seam_mean", "seam_max", "step_mean", "jerk_mean", "limited_commands", "policy_commands", "seams",
            "latency_ms_mean", "delay_steps_mean", "missed_deadlines", "held_for_stale_actions")
    summary = {name: {k: mean_ci([r[k] for r in rs]) for k in keys} for name, rs in runs.items()}
    paired = {k: paired_mean_difference({i: r[k] for i, r in enumerate(runs["naive"])},
                                        {i: r[k] for i, r in enumerate(runs["rtc"])})
              for k in ("seam_mean", "seam_max", "jerk_mean", "limited_commands")}
    results["piper"] = {"runs": runs, "summary": summary, "rtc_vs_naive": paired, "steps": args.piper_steps,
                        "replan_steps": args.piper_replan_steps, "hz": 10, "checkpoint": "tiny",
                        "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------ output
def fmt_rate(c: dict) -> str:
    return f"{100 * c['success']:.0f}% [{100 * c['success_ci95'][0]:.0f}, {100 * c['success_ci95'][1]:.0f}]"


def fmt_mean(m: dict, scale: float = 1.0, digits: int = 4) -> str:
    if m["mean"] is None:
        return "-"
    return f"{scale * m['mean']:.{digits}f} [{scale * m['ci95'][0]:.{digits}f}, {scale * m['ci95'][1]:.{digits}f}]"


def fmt_diff(d: dict, percent: bool = False, digits: int = 4) -> str:
    if d["difference"] is None:
        return "-"
    if percent:
        return f"{100 * d['difference']:+.0f} pts [{100 * d['ci95'][0]:+.0f}, {100 * d['ci95'][1]:+.0f}]"
    rel = f" ({100 * d['relative']:+.0f}%)" if d.get("relative") is not None else ""
    return f"{d['difference']:+.{digits}f} [{d['ci95'][0]:+.{digits}f}, {d['ci95'][1]:+.{digits}f}]{rel}"


def tables_markdown(results: dict) -> str:
    lines = []
    if results.get("reach"):
        lines += ["| D | variant | success [95% CI] | seam discontinuity [95% CI] | mean jerk [95% CI] |",
                  "|---|---|---|---|---|"]
        for d, row in results["reach"].items():
            for v, c in row.items():
                lines.append(f"| {d} | {v} | {fmt_rate(c)} | {fmt_mean(c['seam_mean'])} | {fmt_mean(c['jerk_mean'])} |")
        lines += ["", "Paired at the same D (this - baseline, 95% bootstrap over episodes; success also McNemar's p):",
                  "", "| D | variant | vs | success | seam discontinuity | mean jerk |", "|---|---|---|---|---|---|"]
        for d, row in results["reach"].items():
            for v, c in row.items():
                for base in ("naive", "opg+ccr", "opg"):
                    if f"vs_{base}" not in c:
                        continue
                    s = c[f"vs_{base}"]
                    lines.append(f"| {d} | {v} | {base} | {fmt_diff(s['success'], percent=True)} "
                                 f"(p={s['success']['p_value']:.2g}) | {fmt_diff(s['seam_mean'])} | "
                                 f"{fmt_diff(s['jerk_mean'])} |")
    for d, diag in (results.get("diagnosis") or {}).items():
        lines += ["", f"Each half of opg+ccr at D={d}, and a short RTC horizon (_h: --rtc-horizon "
                  f"{results['replan_steps']}) (this - baseline, paired):", "",
                  "| variant | success [95% CI] | vs | success difference | seam discontinuity | mean jerk |",
                  "|---|---|---|---|---|---|"]
        for v, c in diag.items():
            for base in ("naive", "opg"):
                if f"vs_{base}" in c:
                    s = c[f"vs_{base}"]
                    lines.append(f"| {v} | {fmt_rate(c)} | {base} | {fmt_diff(s['success'], percent=True)} "
                                 f"(p={s['success']['p_value']:.2g}) | {fmt_diff(s['seam_mean'])} | "
                                 f"{fmt_diff(s['jerk_mean'])} |")
    lib = results.get("libero")
    if lib:
        lines += ["", f"LIBERO-{lib['suite']}, tasks {lib['tasks']}, {lib['episodes_per_task']} episodes per task, "
                  f"{lib['max_steps']} steps, replan {lib['replan_steps']}, tiny checkpoint (random weights); "
                  "seams and jerk of the executed end-effector delta and gripper (mean [95% t CI] over episodes; "
                  "the paired difference against the same variant without RTC, bootstrap 95%):", "",
                  "| D | variant | seam discontinuity | step within a chunk | mean jerk | vs | seam difference | "
                  "jerk difference |", "|---|---|---|---|---|---|---|---|"]
        for d, row in lib["cells"].items():
            for v, c in row.items():
                base = next((b for b in ("naive", "opg") if f"vs_{b}" in c), None)
                diff = (f"{base} | {fmt_diff(c[f'vs_{base}']['seam_mean'])} | {fmt_diff(c[f'vs_{base}']['jerk_mean'])}"
                        if base else " | | ")
                lines.append(f"| {d} | {v} | {fmt_mean(c['seam_mean'])} | {fmt_mean(c['step_mean'])} | "
                             f"{fmt_mean(c['jerk_mean'])} | {diff} |")
    pip = results.get("piper")
    if pip:
        s = pip["summary"]
        lines += ["", f"Fake PiPer, tiny checkpoint, 10 Hz, {pip['steps']} steps, replan {pip['replan_steps']}, "
                  f"{len(pip['runs']['naive'])} runs each (mean [95% t CI] over runs):", "",
                  "| | round trip (ms) | delay (steps) | seams | seam discontinuity (rad) | seam max (rad) | "
                  "jerk (rad/step³) | limited commands |", "|---|---|---|---|---|---|---|---|"]
        for name in ("naive", "rtc"):
            m = s[name]
            lines.append(f"| {name} | {fmt_mean(m['latency_ms_mean'], digits=0)} | "
                         f"{fmt_mean(m['delay_steps_mean'], digits=2)} | {fmt_mean(m['seams'], digits=1)} | "
                         f"{fmt_mean(m['seam_mean'])} | {fmt_mean(m['seam_max'])} | {fmt_mean(m['jerk_mean'])} | "
                         f"{fmt_mean(m['limited_commands'], digits=1)} of {m['policy_commands']['mean']:.0f} |")
        p = pip["rtc_vs_naive"]
        lines += ["", "rtc - naive, paired by run index (bootstrap 95%): seam " + fmt_diff(p["seam_mean"]) +
                  ", seam max " + fmt_diff(p["seam_max"]) + ", jerk " + fmt_diff(p["jerk_mean"]) +
                  ", limited commands " + fmt_diff(p["limited_commands"], digits=1)]
    return "\n".join(lines)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reach = results["reach"]
    delays = [int(d) for d in reach]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for i, v in enumerate(VARIANTS):
        cells = [reach[str(d)][v] for d in delays if v in reach[str(d)]]
        xs = np.array(delays[:len(cells)]) + (i - 1.5) * 0.07
        ys = [100 * c["success"] for c in cells]
        err = [[100 * (c["success"] - c["success_ci95"][0]) for c in cells],
               [100 * (c["success_ci95"][1] - c["success"]) for c in cells]]
        axes[0].errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=v)
        for ax, m in ((axes[1], "seam_mean"), (axes[2], "jerk_mean")):
            ms = [c[m] for c in cells]
            ax.errorbar(xs, [x["mean"] for x in ms], yerr=[[x["mean"] - x["ci95"][0] for x in ms],
                                                            [x["ci95"][1] - x["mean"] for x in ms]],
                        marker="o", capsize=3, label=v)
    axes[0].set(xlabel="inference delay D (steps)", ylabel="success (%), Wilson 95%", title="success")
    axes[1].set(xlabel="inference delay D (steps)", ylabel="||a_new - a_old|| at a seam", title="seam discontinuity")
    axes[2].set(xlabel="inference delay D (steps)", ylabel="mean ||Δ² a|| (per step³)", title="mean jerk")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xticks(delays)
    axes[1].set_ylim(bottom=0)
    axes[2].set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"reach ({results['split']}), checkpoint {results['checkpoint']}, replan {results['replan_steps']}, "
                 f"{results['episodes_per_cell']} paired episodes per cell", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", default="reach", help="the reach checkpoint (a bundled name or a path)")
    p.add_argument("--episodes", type=int, default=120, help="episodes per reach cell")
    p.add_argument("--split", default="aligned", help="the reach split")
    p.add_argument("--delays", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    p.add_argument("--replan-steps", type=int, default=2, help="the same for every D (chunks need replan + 2D)")
    p.add_argument("--workers", type=int, default=2, help="concurrent reach episodes (connections)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="server torch threads")
    p.add_argument("--piper-runs", type=int, default=4, help="fake-PiPer runs without and with --rtc (0: none)")
    p.add_argument("--piper-steps", type=int, default=150, help="steps per fake-PiPer run (10 Hz)")
    p.add_argument("--piper-replan-steps", type=int, default=5)
    p.add_argument("--libero-episodes", type=int, default=0, help="LIBERO episodes per task and cell (0: none)")
    p.add_argument("--libero-suite", default="goal")
    p.add_argument("--libero-tasks", default="0-2", help="LIBERO task ids (cofact-client libero --tasks)")
    p.add_argument("--libero-max-steps", type=int, default=120)
    p.add_argument("--libero-delays", type=int, nargs="*", default=[0, 2], metavar="D",
                   help="inference delays (the tiny checkpoint's chunk of 10 covers replan 5 + 2D up to D = 2)")
    p.add_argument("--libero-replan-steps", type=int, default=5)
    p.add_argument("--libero-workers", type=int, default=2)
    p.add_argument("--diagnose", type=int, nargs="*", default=[], metavar="D",
                   help="also opg, rtc+opg and rtc+ccr at these D (each half of opg+ccr)")
    p.add_argument("--skip-reach", action="store_true", help="only the fake PiPer (the reach part of --json kept)")
    p.add_argument("--out", default="bench/results/rtc", help="episode logs and PiPer records (resumable)")
    p.add_argument("--json", default="docs/rtc_reach.json")
    p.add_argument("--plot", default="docs/rtc_reach.png")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    results: dict = {"checkpoint": args.ckpt, "split": args.split, "episodes_per_cell": args.episodes,
                     "replan_steps": args.replan_steps, "delays": args.delays, "seed": args.seed,
                     "device": args.device, "server_threads": args.threads, "workers": args.workers,
                     "variants": {k: dict(zip(("mode", "gamma", "beta", "rtc"), v)) for k, v in VARIANTS.items()},
                     "cpus": os.cpu_count(), "load_at_start": os.getloadavg(), "reach": {}}
    if args.skip_reach and Path(args.json).exists():
        results["reach"] = json.loads(Path(args.json).read_text()).get("reach", {})
    elif not args.skip_reach:
        run_reach(args, results)
    if args.libero_episodes:
        run_libero(args, results)
    elif Path(args.json).exists():  # keep the LIBERO figures from the last run that measured them
        results["libero"] = json.loads(Path(args.json).read_text()).get("libero")
    if args.piper_runs:
        run_piper(args, results)
    elif Path(args.json).exists():  # keep the fake PiPer's figures from the last run that measured them
        results["piper"] = json.loads(Path(args.json).read_text()).get("piper")
    results["load_at_end"] = os.getloadavg()
    results["seconds"] = time.perf_counter() - t0
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(results, indent=1))
    if results["reach"]:
        plot(results, Path(args.plot))
    print(tables_markdown(results))
    print(f"\nwrote {args.json}{' and ' + args.plot if results['reach'] else ''} ({results['seconds']:.0f} s, load "
          f"{results['load_at_start'][0]:.1f} -> {results['load_at_end'][0]:.1f}, {os.cpu_count()} CPUs, server "
          f"threads {args.threads})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
