"""`make demo`: start cofact-serve on the bundled `libero-object` checkpoint (a small pi0.5 trained here on the
scripted expert's LIBERO-object demonstrations) and run one LIBERO-object episode through `cofact-client libero`,
with its video; then the vision-override benchmark's calibrated comparison in one screen, on the
benchmark's own paired conflict episodes (evaluation seed 7) through `cofact-client reach`: the control
(`reach-control`, trained without the confounder), the plain pi0.5 fine-tune none vs opg (`reach-plain`) and the
CofactVLA fine-tune none vs opg+ccr (`reach`), each success with its Wilson interval and each intervention's paired
difference to none (bootstrap interval over episodes, McNemar's exact p)."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from cofact_client.vocabulary import preset_flags
from cofact_server.model.checkpoints.loading import BUNDLED
from cofact_server.serving.launch import start_server

INTERVENTIONS = {name: preset_flags(name) for name in ("none", "opg", "opg+ccr")}
# (bundled checkpoint, what it is, the interventions it runs); each row's are paired with its own none
REACH_ROWS = (("reach-control", "control (plain loss, no confounder)", ("none",)),
              ("reach-plain", "pi0.5 fine-tune (plain loss, confounded)", ("none", "opg")),
              ("reach", "CofactVLA fine-tune (CCR + language dropout)", ("none", "opg+ccr")))
BENCHMARK_SEED = 7  # the benchmark's evaluation seed: the demo's episodes are the benchmark's first ones
# where OPG and CFG part (docs/benchmark.md, "Guidance at every scale"): reach-plain at gamma 5, gamma and beta explicit
SCALE_CKPT, SCALE_GAMMA = "reach-plain", 5.0
SCALE_ARMS = {f"{m}@{SCALE_GAMMA:g}": ["--mode", m, "--gamma", f"{SCALE_GAMMA:g}", "--beta", "0"]
              for m in ("opg", "cfg")}
INTERVENTIONS.update(SCALE_ARMS)


LIBERO_CKPT = "libero-object"  # docs/libero.md, "A policy trained here"


def libero_episode(args) -> int:
    server = start_server("--ckpt", LIBERO_CKPT, "--threads", "1", "--device", "cpu", grpc=False)
    try:
        server.wait_ready(120)
        print(f"cofact-serve ({LIBERO_CKPT}) is up on port {server.port}; running one LIBERO-object episode "
              f"(task {args.libero_task}, the benchmark's initial state 0, none of its training placements)",
              flush=True)
        steps = ["--max-steps", str(args.max_steps)] if args.max_steps else []
        return subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "object", "--tasks",
                               str(args.libero_task), "--episodes", "1", *steps, "--mode", "none", "--port",
                               str(server.port), "--out", f"{args.out}/libero",
                               "--video-dir", f"{args.out}/libero/videos"]).returncode
    finally:
        server.stop()


def reach_cell(port: int, out: Path, intervention: str, episodes: int) -> dict[int, bool] | None:
    """One intervention's conflict episodes through cofact-client reach; episode -> success (None: it failed)."""
    rc = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--split", "conflict",
                         "--episodes", str(episodes), "--workers", "16", "--port", str(port), "--out", str(out),
                         "--seed", str(BENCHMARK_SEED), *INTERVENTIONS[intervention]],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
    if rc != 0:
        return None
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return {r["episode"]: bool(r["success"]) for r in records if r.get("condition") == "conflict"}


def rate(outcomes: dict[int, bool]) -> str:
    from cofact_client.paired_stats import wilson

    k, n = sum(outcomes.values()), len(outcomes)
    lo, hi = wilson(k, n)
    return f"{100 * k / n:5.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def comparison_header(reach_episodes: int, control_episodes: int) -> str:
    """What the comparison runs: each fine-tune's cells on the same conflict episodes, the control's on its own."""
    return (f"the vision-override benchmark: {reach_episodes} paired conflict episodes per fine-tune cell, "
            f"{control_episodes} for the control (the instruction names the object that is not visually dominant; "
            f"evaluation seed {BENCHMARK_SEED})")


def rate_of(outcomes: dict[int, bool]) -> str:
    return f"{rate(outcomes)} ({sum(outcomes.values())}/{len(outcomes)})"


def scale_line(args) -> str | None:
    """The plain fine-tune at gamma 5: OPG against CFG on the same conflict episodes (None: a cell failed)."""
    from cofact_client.paired_stats import paired_difference

    server = start_server("--ckpt", SCALE_CKPT, "--threads", "2", "--device", "cpu", "--max-batch", "32", grpc=False,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        server.wait_ready(300)
        cells = {name: reach_cell(server.port, Path(args.out) / "reach" / SCALE_CKPT / name.replace("@", "_g"), name,
                                  args.reach_episodes) for name in SCALE_ARMS}
    finally:
        server.stop()
    if any(c is None for c in cells.values()):
        return None
    opg, cfg = (cells[f"{m}@{SCALE_GAMMA:g}"] for m in ("opg", "cfg"))
    d = paired_difference(cfg, opg)
    what = f"pi0.5 fine-tune at gamma {SCALE_GAMMA:g}, opg against cfg"
    return (f"  {what:<46} ({SCALE_CKPT:<13}) cfg {rate_of(cfg)}   opg {rate_of(opg)}: "
            f"{100 * d.difference:+.1f} points [{100 * d.ci95[0]:+.1f}, {100 * d.ci95[1]:+.1f}], p={d.p_value:.2g}")


def reach_comparison(args) -> int:
    from cofact_client.paired_stats import paired_difference

    rows = [row for row in REACH_ROWS if BUNDLED.get(row[0], Path("/nonexistent")).is_dir()]
    print(f"\n{comparison_header(args.reach_episodes, args.control_episodes)}", flush=True)
    lines = []
    for ckpt, what, interventions in rows:
        server = start_server("--ckpt", ckpt, "--threads", "2", "--device", "cpu", "--max-batch", "32", grpc=False,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            server.wait_ready(300)
            cells = {}
            for name in interventions:
                cells[name] = reach_cell(server.port, Path(args.out) / "reach" / ckpt / name.replace("+", "_"), name,
                                         args.control_episodes if ckpt == "reach-control" else args.reach_episodes)
                if cells[name] is None:
                    return 1
        finally:
            server.stop()
        line = f"  {what:<46} ({ckpt:<13}) none {rate_of(cells['none'])}"
        for name in interventions[1:]:
            d = paired_difference(cells["none"], cells[name])
            line += (f"   {name} {rate_of(cells[name])}: {100 * d.difference:+.1f} points "
                     f"[{100 * d.ci95[0]:+.1f}, {100 * d.ci95[1]:+.1f}], p={d.p_value:.2g}")
        lines.append(line)
        print(line, flush=True)
    if SCALE_CKPT in [r[0] for r in rows]:
        line = scale_line(args)
        if line is None:
            return 1
        lines.append(line)
        print(line, flush=True)
    missing = [ckpt for ckpt, _, _ in REACH_ROWS if ckpt not in [r[0] for r in rows]]
    print("\nreach world, conflict split (success [95% Wilson]; difference to none paired over the same episodes):")
    print("\n".join(lines))
    if missing:
        print(f"  (not bundled: {', '.join(missing)})")
    print("every intervention, split, confounder and seed: docs/benchmark.md, \"Does it work?\"")
    return 0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--max-steps", type=int, default=None, help="the LIBERO episode's step limit (default: the suite's)")
    p.add_argument("--libero-task", type=int, default=0, help="the LIBERO-object task of the episode (0 or 1: trained)")
    p.add_argument("--reach-episodes", type=int, default=200, help="paired conflict episodes per fine-tune cell")
    p.add_argument("--control-episodes", type=int, default=100, help="conflict episodes of the control")
    p.add_argument("--out", default="out/demo", help="emptied first: every demo starts afresh")
    args = p.parse_args(argv)
    shutil.rmtree(args.out, ignore_errors=True)  # the clients resume a folder; a demo should not
    rc = libero_episode(args)
    if rc == 0 and BUNDLED["reach"].is_dir():
        rc = reach_comparison(args)
    sys.exit(rc)


if __name__ == "__main__":
    main()
