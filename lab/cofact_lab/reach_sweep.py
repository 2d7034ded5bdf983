"""Guidance at every scale on the reaching benchmark: every mode over a range of gamma (and CCR over beta), paired.

For each model (the bundled size seed-0 fine-tunes: `reach-plain`, the plain loss, and `reach`, CofactVLA's),
evaluation seed and split (conflict, aligned), one `cofact-client reach` run of --episodes episodes per arm, all
against one cofact-serve per model; every arm meets the same scenes and per-request noise seeds, so each is
compared with `none` (and OPG with CFG) episode by episode. Gamma and beta are always sent explicitly (`none` is
mode none, gamma 0, beta 0). The gamma conventions are the engine's: opg/add/sub are v_cond + gamma * direction
(gamma 0 is `none`); cfg is v_uncond + gamma (v_cond - v_uncond) (gamma 1 is `none`, gamma 0 the instruction
removed).

Cells run in priority order (--tiers), each resumable from its episode log under --root; a finished cell also
leaves ROOT/MODEL/sSEED/SPLIT/ARM/cell.json, its outcomes and out-of-distribution figures (cell_summary). A stop at
any point loses at most the episodes in flight. --collect writes every finished cell's record to
docs/reach/sweep/cells.jsonl, which bench/reach_report.py reads.

    python bench/reach_sweep.py --root /abs/runs/sweep --seeds 7 --tiers core addsub ccr
    python bench/reach_sweep.py --root /abs/runs/sweep --collect
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DOCS = Path(__file__).resolve().parents[2] / "docs" / "reach" / "sweep"
MODELS = ("reach-plain", "reach")
SPLITS = ("conflict", "aligned")
GAMMAS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0)
ADD_SUB_GAMMAS = (0.5, 1.0, 2.0)
OPG_CCR_BETA = 0.15
CCR_BETAS = (0.15, 0.5, 1.0)  # beta 0 is `none` (ccr) and opg at the same gamma (opg+ccr)
CCR_GAMMA = 2.0  # opg+ccr's gamma in the beta sweep: the benchmark's default


@dataclass(frozen=True)
class Arm:
    mode: str
    gamma: float
    beta: float
    label: str  # the mode as reported: none, opg, cfg, add, sub, ccr, opg+ccr

    @property
    def name(self) -> str:
        return f"{self.label}_g{self.gamma:g}_b{self.beta:g}"


NONE = Arm("none", 0.0, 0.0, "none")


def tier_arms(tier: str) -> list[Arm]:
    """The arms of one tier, in the order they run."""
    if tier == "core":  # opg and cfg at every gamma, interleaved so a stop leaves matched pairs
        return [NONE] + [Arm(m, g, 0.0, m) for g in GAMMAS for m in ("opg", "cfg")]
    if tier == "addsub":
        return [Arm(m, g, 0.0, m) for g in ADD_SUB_GAMMAS for m in ("add", "sub")]
    if tier == "opgccr":  # opg+ccr beside opg at every gamma
        return [Arm("opg", g, OPG_CCR_BETA, "opg+ccr") for g in GAMMAS if g > 0]
    if tier == "ccr":  # CCR over its range, alone and under opg
        return ([Arm("none", 0.0, b, "ccr") for b in CCR_BETAS]
                + [Arm("opg", CCR_GAMMA, b, "opg+ccr") for b in CCR_BETAS])
    raise ValueError(f"unknown tier {tier!r}; expected one of {TIERS}")


TIERS = ("core", "addsub", "opgccr", "ccr")


@dataclass(frozen=True)
class Cell:
    model: str
    seed: int
    split: str
    arm: Arm

    def folder(self, root: Path) -> Path:
        return root / self.model / f"s{self.seed}" / self.split / self.arm.name


def plan(models: list[str], seeds: list[int], splits: list[str], tiers: list[str]) -> list[Cell]:
    """Every cell, in priority order: seed, then tier, then split, then model (so the first seed's core tier
    finishes for both models and both splits before anything else), then the tier's arms."""
    cells, seen = [], set()
    for seed in seeds:
        for tier in tiers:
            for split in splits:
                for model in models:
                    for arm in [NONE] + tier_arms(tier):
                        c = Cell(model, seed, split, arm)
                        if c not in seen:
                            seen.add(c)
                            cells.append(c)
    return cells


def training_action_range(ckpt: str) -> tuple[list[float], list[float]]:
    """The training data's action range per real dimension (the min and max the checkpoint's unnormaliser holds,
    computed over every frame of its demonstrations)."""
    from safetensors.numpy import load_file

    from cofact_server.model.checkpoints.loading import resolve_checkpoint

    files = sorted(resolve_checkpoint(ckpt).glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    if not files:
        raise FileNotFoundError(f"{ckpt}: no unnormalizer statistics (policy_postprocessor_step_*) to read")
    stats = load_file(str(files[0]))
    return stats["action.min"][:2].astype(float).tolist(), stats["action.max"][:2].astype(float).tolist()


def third_difference_jerk(actions: list[list[float]]) -> float | None:
    """Mean ||third difference|| of the executed position targets (jerk of a position signal, per step^3)."""
    if len(actions) < 4:
        return None
    a = np.asarray(actions, np.float64)
    return float(np.linalg.norm(np.diff(a, n=3, axis=0), axis=1).mean())


def cell_summary(records: list[dict], action_range: tuple[list[float], list[float]], radius: float) -> dict:
    """A finished cell's outcomes and what 'out of distribution' means here, measured: the share of executed actions
    outside the training data's action range (either coordinate), their mean distance outside it, the chunk seam
    (the jump where a new chunk takes over) and the jerk, and the share of episodes that end on no object."""
    from cofact_client.paired_stats import wilson

    lo, hi = np.asarray(action_range[0]), np.asarray(action_range[1])
    acts = [np.asarray(r.get("executed_actions") or np.zeros((0, 2)), np.float64).reshape(-1, 2) for r in records]
    allacts = np.concatenate(acts) if acts else np.zeros((0, 2))
    outside = np.maximum(lo - allacts, 0) + np.maximum(allacts - hi, 0)  # distance outside, per coordinate
    n, k = len(records), sum(bool(r["success"]) for r in records)

    def mean(key: str) -> float | None:
        vals = [r[key] for r in records if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    jerks = [j for j in (third_difference_jerk(r.get("executed_actions") or []) for r in records) if j is not None]
    nearest = [r.get("nearest_object_distance") for r in records]
    return {"episodes": n, "successes": k, "success": k / n, "ci95": list(wilson(k, n)),
            "outcomes": "".join("1" if r["success"] else "0" for r in sorted(records, key=lambda r: r["episode"])),
            "ended_on_dominant": sum(bool(r.get("ended_on_dominant")) for r in records) / n,
            "ended_on_no_object": (sum(d > radius for d in nearest if d is not None) / n
                                   if all(d is not None for d in nearest) else None),
            "actions": int(len(allacts)),
            "actions_outside_training_range": float((outside.max(axis=1) > 0).mean()) if len(allacts) else None,
            "mean_distance_outside": float(np.linalg.norm(outside, axis=1).mean()) if len(allacts) else None,
            "seam_mean": mean("seam_mean"), "seam_max_mean": mean("seam_max"), "step_mean": mean("step_mean"),
            "jerk2_mean": mean("jerk_mean"), "jerk3_mean": float(np.mean(jerks)) if jerks else None}


def done_records(folder: Path, split: str, episodes: int) -> list[dict] | None:
    """The cell's records if every episode finished without error, else None (the cell still has to run)."""
    from cofact_sim.episode_log import EpisodeLog

    if not (folder / "episodes.jsonl").is_file():
        return None
    records = [r for r in EpisodeLog(folder).latest() if r["condition"] == split and r["episode"] < episodes]
    if len(records) < episodes or any(r["status"] == "error" for r in records):
        return None
    return records


def run(args) -> int:
    from cofact_lab.reach_benchmark import reach_records, serve
    from cofact_sim.reach_world import WorldConfig

    root = Path(args.root)
    cells = plan(args.models, args.seeds, args.splits, args.tiers)
    todo = [c for c in cells if not (c.folder(root) / "cell.json").is_file()]
    print(f"reach sweep: {len(cells)} cells, {len(cells) - len(todo)} already finished, {len(todo)} to run "
          f"({args.episodes} episodes each)", flush=True)
    ranges = {m: training_action_range(m) for m in args.models}
    radius = WorldConfig().success_radius
    t0, finished = time.perf_counter(), 0
    server, served = None, None
    try:
        for i, c in enumerate(todo):
            if server is None or served != c.model:
                if server is not None:
                    server.stop()
                server, served = serve(c.model, args), c.model
            folder = c.folder(root)
            folder.mkdir(parents=True, exist_ok=True)
            records = reach_records(server.port, folder, c.split, args.episodes,
                                    ["--workers", str(args.workers), "--mode", c.arm.mode, "--gamma", str(c.arm.gamma),
                                     "--beta", str(c.arm.beta), "--seed", str(c.seed)])
            summary = {"model": c.model, "seed": c.seed, "split": c.split, "mode": c.arm.mode, "gamma": c.arm.gamma,
                       "beta": c.arm.beta, "label": c.arm.label, "server_threads": args.threads,
                       "training_action_range": ranges[c.model], **cell_summary(records, ranges[c.model], radius)}
            (folder / "cell.json").write_text(json.dumps(summary, indent=1) + "\n")
            finished += 1
            spent = time.perf_counter() - t0
            left = (len(todo) - i - 1) * spent / finished
            print(f"[{len(cells) - len(todo) + i + 1}/{len(cells)}] {c.model} s{c.seed} {c.split:<8} {c.arm.name:<18} "
                  f"{100 * summary['success']:5.1f}%  outside range "
                  f"{100 * summary['actions_outside_training_range']:.1f}%"
                  f"  ({spent:.0f} s, about {left / 60:.0f} min left)", flush=True)
    finally:
        if server is not None:
            server.stop()
    return 0


def collect(root: Path, out: Path = DOCS) -> int:
    """Every finished cell's record, one JSON line each (portable: no paths), to OUT/cells.jsonl."""
    rows = [json.loads(p.read_text()) for p in sorted(root.glob("*/s*/*/*/cell.json"))]
    out.mkdir(parents=True, exist_ok=True)
    rows.sort(key=lambda r: (r["model"], r["seed"], r["split"], r["label"], r["gamma"], r["beta"]))
    (out / "cells.jsonl").write_text("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in rows))
    print(f"wrote {len(rows)} cells to {out / 'cells.jsonl'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, help="episode logs and cell records go under ROOT/MODEL/sSEED/SPLIT/ARM/")
    p.add_argument("--models", nargs="+", default=list(MODELS), help="checkpoints (bundled names or paths)")
    p.add_argument("--seeds", nargs="+", type=int, default=[7], help="evaluation seeds, in the order they run")
    p.add_argument("--splits", nargs="+", default=list(SPLITS), choices=SPLITS)
    p.add_argument("--tiers", nargs="+", default=["core"], choices=TIERS,
                   help="core: none, opg and cfg at every gamma; addsub; opgccr: opg+ccr (beta 0.15) at every gamma; "
                        "ccr: ccr and opg+ccr (gamma 2) at beta 0.15, 0.5, 1.0")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--workers", type=int, default=32, help="concurrent episodes (the server batches them)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="server torch threads")
    p.add_argument("--max-batch", type=int, default=32)
    p.add_argument("--ready-timeout", type=float, default=300)
    p.add_argument("--list", action="store_true", help="print the plan and what is finished, run nothing")
    p.add_argument("--collect", action="store_true", help="write the finished cells to docs/reach/sweep/cells.jsonl")
    args = p.parse_args(argv)
    root = Path(args.root)
    if args.collect:
        return collect(root)
    if args.list:
        for c in plan(args.models, args.seeds, args.splits, args.tiers):
            state = "done" if (c.folder(root) / "cell.json").is_file() else "todo"
            print(f"{state}  {c.model} s{c.seed} {c.split} {c.arm.name}")
        return 0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
