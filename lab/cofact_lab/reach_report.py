"""Regenerate the reach benchmark's tables and plots (docs/benchmark.md) from the measured files in docs/reach/.

Inputs (each written by a command in docs/benchmark.md):
  results_<model>.json   bench/bench_reach.py on each confounded model (with the control's calibration)
  probe_<run>.json       cofact-train-reach's probe at every save (probe.json of a run), one per training run
  finetune_sweep.json    which fine-tunes were tried and what their probes and conflict successes were
Outputs: docs/reach/report.md, docs/benchmark.md between the reach-report markers, sweeps.png and probes.png.

  confounders/CELL/       per confounder x training seed (bench/bench_confounders.py): cell.json, results_ARM.json,
                         diagnosis.json (bench/reach_diagnosis.py), copied by --collect-confounders ROOT

    python bench/reach_report.py [--collect NAME=RUN_DIR ... [--choice TEXT]]
                                 [--collect-confounders ROOT [--variant NAME]]
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the checkout (lab/cofact_lab/ is two below it)
DOCS = ROOT / "docs" / "reach"
PAGE = ROOT / "docs" / "benchmark.md"  # the benchmark's page, whose links are relative to docs/
BEGIN, END = "<!-- reach-report:begin (bench/reach_report.py) -->", "<!-- reach-report:end -->"
SPLITS = ("aligned", "conflict", "ood", "paraphrase")
MODELS = {"cofact": "CofactVLA fine-tune (CCR + language dropout; bundled `reach`)",
          "plain": "pi0.5 fine-tune (plain loss)",
          "control": "control (plain loss, no confounder; bundled `reach-control`)"}


def pct(c: dict) -> str:
    return f"{100 * c['success']:.1f} [{100 * c['ci95'][0]:.0f}, {100 * c['ci95'][1]:.0f}]"


def paired(p: dict | None) -> str:
    if not p:
        return ""
    mark = "**" if p["significant"] else ""
    return f" {mark}{100 * p['difference']:+.1f}{mark} (p={p['p_value']:.2g})"


def calibration_md(results: dict) -> str:
    c = results["calibration"]
    probe = c["probe"]
    rows = ["| control | probe: word swap changes the pick | aligned | conflict |", "|---|---|---|---|",
            f"| with the instruction | {100 * probe['swap_changes_pick']:.1f}% ({probe['samples']} samples) | "
            f"{pct(c['none']['aligned'])} | {pct(c['none']['conflict'])} |",
            f"| instruction removed | | {pct(c['no_instruction']['aligned'])} | "
            f"{pct(c['no_instruction']['conflict'])} |"]
    verdict = ("**The control passes the 80% bar** (probe, aligned and conflict)." if c["passed"] else
               f"**The control is below the 80% bar** ({', '.join(c['below_bar'])}): the tables below do not test "
               "the method.")
    return "\n".join(rows) + "\n\n" + verdict


def table_md(models: dict[str, dict]) -> str:
    """Table 3: per model and intervention, success [95% Wilson] and the paired difference to none."""
    splits = [s for s in SPLITS if all(s in r["table"].get("none", {}) for r in models.values())]
    head = "| model | intervention | " + " | ".join(splits) + " |"
    rows = [head, "|---|---|" + "---|" * len(splits)]
    for key, res in models.items():
        probe = res["probe"]["swap_changes_pick"]
        label = f"{MODELS.get(key, key)}, probe {100 * probe:.1f}%"
        for name, per_split in res["table"].items():
            rows.append(f"| {label} | {name} | " + " | ".join(pct(per_split[s]) + paired(per_split[s].get("vs_none"))
                                                              for s in splits) + " |")
            label = ""
        ni = res.get("no_instruction")
        if ni:
            rows.append("| | instruction removed | " + " | ".join(pct(ni[s]) + paired(ni[s].get("vs_none"))
                                                                for s in splits) + " |")
    return "\n".join(rows)


def more_md(models: dict[str, dict]) -> str:
    """The conflict split with more episodes, for the interventions whose 200-episode differences are small."""
    names = list(next(iter(models.values()))["table"])
    rows = ["| model | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key, res in models.items():
        n = res["table"]["none"]["conflict"]["episodes"]
        rows.append(f"| {MODELS.get(key, key)} ({n} episodes) | " + " | ".join(
            pct(res["table"][name]["conflict"]) + paired(res["table"][name]["conflict"].get("vs_none"))
            for name in names) + " |")
    return "\n".join(rows)


def placements_md(runs: dict[str, dict]) -> str:
    """CCR alone and opg+ccr with layers 2, 3 cleaned, inside the backbone pass (forward) or on its cache."""
    rows = ["| model | placement | ccr: conflict | ccr: aligned | opg+ccr: conflict | opg+ccr: aligned |",
            "|---|---|---|---|---|---|"]
    for key, res in runs.items():
        model, _, placement = key.partition("_layers23_")
        cells = [res["table"][name][split] for name in ("ccr", "opg+ccr") for split in ("conflict", "aligned")]
        rows.append(f"| {MODELS.get(model, model)} | {placement} | "
                    + " | ".join(pct(c) + paired(c.get("vs_none")) for c in cells) + " |")
    return "\n".join(rows)


def sweeps_md(models: dict[str, dict]) -> str:
    rows = []
    for key, res in models.items():
        for sweep, symbol in (("gamma_sweep", "γ (β = 0.15)"), ("beta_sweep", "β (γ = 2)")):
            if sweep in res:
                pts = ", ".join(f"{p['value']:g}: {pct(p)}{paired(p.get('vs_none'))}" for p in res[sweep])
                rows.append(f"- **{MODELS.get(key, key)}, {symbol}:** {pts}")
    return "\n".join(rows)


def finetune_md(sweep: dict) -> str:
    """Each fine-tune tried: from which save of the control run, its data and loss, and the probe at every save."""
    rows = ["| fine-tune | from the control run at (probe) | confounder rate | lr (schedule) | probe at each save: "
            "step: word swap changes the pick / picks the named object |", "|---|---|---|---|---|"]
    for run in sweep["runs"]:
        points = ", ".join(f"{p['step']}: {100 * p['probe']:.0f} / {100 * p['named']:.0f}%" for p in run["points"])
        init = f"step {run['init_steps']} ({100 * run['init_probe']:.1f}%)" if run.get("init_probe") is not None else ""
        rows.append(f"| {run['name']} ({run['training']}) | {init} | {run['rate']} | {run['lr']:g} "
                    f"({run['planned_steps']} steps) | {points} |")
    return "\n".join(rows) + ("\n\n" + sweep["choice"] if sweep.get("choice") else "")


def plot_probes(curves: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for name, probes in curves.items():
        steps = sorted(int(s) for s in probes)
        ax.plot(steps, [100 * probes[str(s)]["swap_changes_pick"] for s in steps], marker="o", ms=3, label=name)
    ax.axhline(80, color="grey", ls="--", lw=1)
    ax.set(xlabel="training step", ylabel="word swap changes the pick (%)", ylim=(-2, 102),
           title="word-swap probe at every save (200 samples each)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_sweeps(models: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, sweep, label in ((axes[0], "gamma_sweep", "γ (OPG scale), β = 0.15"),
                             (axes[1], "beta_sweep", "β (CCR strength), γ = 2")):
        for i, (key, res) in enumerate(models.items()):
            pts = res.get(sweep)
            if not pts:
                continue
            span = (max(p["value"] for p in pts) - min(p["value"] for p in pts)) or 1.0
            xs = [p["value"] + 0.008 * span * (i - 0.5) for p in pts]  # a small offset keeps the bars apart
            ys = [100 * p["success"] for p in pts]
            err = [[100 * (p["success"] - p["ci95"][0]) for p in pts],
                   [100 * (p["ci95"][1] - p["success"]) for p in pts]]
            line = ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=MODELS.get(key, key))
            none = res["table"].get("none", {}).get("conflict")
            if none:
                ax.axhline(100 * none["success"], color=line[0].get_color(), ls=":", lw=1)
        ax.set(xlabel=label, title="conflict split (dotted: none)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (%), 95% Wilson CI")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------- across confounders and training seeds
CONF = DOCS / "confounders"
CELLS = [(c, s) for s in (0, 1) for c in ("size", "brightness", "place")]
ARM_LABELS = {"plain": "pi0.5 fine-tune (plain loss)", "cofact": "CofactVLA fine-tune (CCR + language dropout)"}
CELL_INTERVENTIONS = ("none", "cfg", "opg", "opg+ccr", "ccr")
CELL_SPLITS = ("conflict", "aligned")


def cell_results(folder: Path) -> tuple[dict, dict[str, dict]]:
    """A cell's record (cell.json) and its models' bench_reach results (results_ARM.json, or the files the record
    points to: the original cell (size, seed 0) keeps its results where the tables above read them)."""
    record = json.loads((folder / "cell.json").read_text()) if (folder / "cell.json").is_file() else {}
    results = {}
    for arm in ARM_LABELS:
        f = folder / record.get("results", {}).get(arm, f"results_{arm}.json")
        if f.is_file():
            results[arm] = json.loads(f.read_text())
    return record, results


def cell_status(record: dict) -> str:
    """What a cell that was not evaluated got to, from its record."""
    saves = record.get("stage1_saves") or []
    if not record:
        return "not run (not started)"
    if not saves:
        return "not run (stage 1 had no save yet)"
    last = saves[-1]
    if not record.get("control"):
        return (f"not run: stage 1 not bound (last save step {last['step']}, probe "
                f"{100 * last['probe']['swap_changes_pick']:.1f}%)")
    done = [a for a, st in (record.get("stage2") or {}).items() if st.get("model")]
    return (f"not run: control bound at step {record['control']['step']} "
            f"(probe {100 * record['control']['probe']['swap_changes_pick']:.1f}%); stage 2 done for "
            f"{', '.join(done) or 'neither model'}")


def overridden(per: dict) -> str:
    """The share of conflict episodes that ended on the confounder's object: the override itself, where a failure
    can also be a reach that ends on neither object."""
    c = per.get("conflict", {})
    return f"{100 * c['ended_on_dominant']:.1f}" if "ended_on_dominant" in c else ""


def cells_md(cells: dict[str, tuple[dict, dict]]) -> str:
    """Confounder x seed x model x intervention: success [95% Wilson] and the paired difference to none."""
    rows = ["| confounder | seed | model (probe) | intervention | " + " | ".join(CELL_SPLITS)
            + " | conflict: ended on the confounder's object |", "|---|---|---|---|" + "---|" * (len(CELL_SPLITS) + 1)]
    for key, (record, results) in cells.items():
        conf, _, seed = key.partition("_s")
        if not results:
            rows.append(f"| {conf} | {seed} | | | {cell_status(record)} |" + " |" * len(CELL_SPLITS))
            continue
        calib = next(iter(results.values()))["calibration"]
        ctl = f"control (probe {100 * calib['probe']['swap_changes_pick']:.1f}%)"
        init = record.get("init")
        if init:  # where stage 2 started: the save (or refined save) nearest the protocol's level
            ctl += (f"; fine-tunes from step {init['step']} ({100 * init['probe']['swap_changes_pick']:.1f}%"
                    f"{', refined' if init['segment'].startswith('refine_') else ''})")
        rows.append(f"| {conf} | {seed} | {ctl} | none | "
                    + " | ".join(pct(calib["none"][s]) if s in calib["none"] else "" for s in CELL_SPLITS)
                    + f" | {overridden(calib['none'])} |")
        for arm, res in results.items():
            label = f"{ARM_LABELS[arm]} ({100 * res['probe']['swap_changes_pick']:.1f}%)"
            for name in CELL_INTERVENTIONS:
                per = res["table"].get(name)
                if not per:
                    continue
                rows.append(f"| | | {label} | {name} | " + " | ".join(
                    (pct(per[s]) + paired(per[s].get("vs_none"))) if s in per else "" for s in CELL_SPLITS)
                    + f" | {overridden(per)} |")
                label = ""
            if all(n in res["table"] for n in ("opg", "cfg")):  # the paper's own claim, on the same episodes
                rows.append("| | | | opg against cfg | "
                            + " | ".join(opg_against_cfg(res["table"], s) for s in CELL_SPLITS) + " | |")
    return "\n".join(rows)


def opg_against_cfg(table: dict, split: str) -> str:
    """OPG's success minus CFG's on the same episodes, with its interval and exact McNemar p."""
    from cofact_client.paired_stats import paired_difference

    if any(split not in table[n] for n in ("opg", "cfg")):
        return ""
    d = paired_difference({int(e): v for e, v in table["cfg"][split]["outcomes"].items()},
                          {int(e): v for e, v in table["opg"][split]["outcomes"].items()})
    mark = "**" if d.p_value < 0.05 else ""
    return (f"{mark}{100 * d.difference:+.1f}{mark} [{100 * d.ci95[0]:+.1f}, {100 * d.ci95[1]:+.1f}] "
            f"(p={d.p_value:.2g})")


def pooled(cells: dict[str, tuple[dict, dict]], arm: str, name: str, split: str, against: str = "none",
           resamples: int = 4000) -> dict | None:
    """An intervention's difference to another (none by default) pooled over the evaluated cells: the
    episode-weighted mean difference, a 95% interval from a bootstrap over cells and then episodes within them, and
    the exact stratified McNemar test (under no effect every discordant episode, in whichever cell, favours either
    arm with p = 1/2)."""
    from cofact_client.paired_stats import stratified_difference

    pairs = []
    for _, results in cells.values():
        res = results.get(arm)
        if not res or any(split not in res["table"].get(n, {}) for n in (name, against)):
            continue
        pairs.append((res["table"][against][split]["outcomes"], res["table"][name][split]["outcomes"]))
    if not pairs:
        return None
    d = stratified_difference(pairs, resamples)
    return {"cells": d.strata, "episodes": d.episodes, "difference": d.difference, "ci95": list(d.ci95),
            "p_value": d.p_value, "only_none": d.only_a, "only_this": d.only_b}


# the pooled table's rows: each intervention against none, then the paper's own claim, OPG against CFG
POOLED_ROWS = [(name, "none") for name in CELL_INTERVENTIONS[1:]] + [("opg", "cfg")]


def pooled_md(cells: dict[str, tuple[dict, dict]]) -> str:
    head = " | ".join(f"{s}: pooled difference [95%], p (cells, episodes)" for s in CELL_SPLITS)
    rows = [f"| model | intervention (against) | {head} |", "|---|---|" + "---|" * len(CELL_SPLITS)]
    for arm, label in ARM_LABELS.items():
        for name, against in POOLED_ROWS:
            parts = []
            for split in CELL_SPLITS:
                r = pooled(cells, arm, name, split, against)
                if r is None:
                    parts.append("")
                    continue
                mark = "**" if r["p_value"] < 0.05 else ""
                parts.append(f"{mark}{100 * r['difference']:+.1f}{mark} [{100 * r['ci95'][0]:+.1f}, "
                             f"{100 * r['ci95'][1]:+.1f}], p={r['p_value']:.2g} ({r['cells']}, {r['episodes']})")
            if any(parts):
                rows.append(f"| {label} | {name} ({against}) | " + " | ".join(parts) + " |")
    return "\n".join(rows)


def plot_gains(cells: dict[str, tuple[dict, dict]], path: Path, split: str = "conflict") -> None:
    """Each intervention's paired difference to none on one split, per evaluated cell and pooled, with 95%
    intervals: one panel per fine-tune."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = CELL_INTERVENTIONS[1:]
    rows = [*cells, "pooled"]
    fig, axes = plt.subplots(1, len(ARM_LABELS), figsize=(10, 0.55 * len(rows) + 1.6), sharey=True)
    for ax, (arm, label) in zip(axes, ARM_LABELS.items()):
        for j, name in enumerate(names):
            ys, xs, lo, hi = [], [], [], []
            for i, key in enumerate(rows):
                if key == "pooled":
                    r = pooled(cells, arm, name, split)
                    d = r and {"difference": r["difference"], "ci95": r["ci95"]}
                else:
                    d = cells[key][1].get(arm, {}).get("table", {}).get(name, {}).get(split, {}).get("vs_none")
                if not d:
                    continue
                ys.append(i + 0.15 * (j - (len(names) - 1) / 2))  # a small offset keeps the interventions apart
                xs.append(100 * d["difference"])
                lo.append(100 * (d["difference"] - d["ci95"][0]))
                hi.append(100 * (d["ci95"][1] - d["difference"]))
            ax.errorbar(xs, ys, xerr=[lo, hi], fmt="o", ms=4, capsize=2, label=name)
        ax.axvline(0, color="grey", lw=1)
        ax.axhline(len(rows) - 1.5, color="grey", lw=0.5, ls=":")
        ax.set(xlabel=f"{split}: success minus none (points), 95% CI", title=label)
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(range(len(rows)), rows)
    axes[0].invert_yaxis()
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def diagnosis_md(folder: Path, key: str) -> str:
    """reach_diagnosis.py's figures for one cell: what OPG has to work with, by the unguided episode's outcome."""
    diag = json.loads((folder / "diagnosis.json").read_text())
    rows = ["| model | unguided outcome (episodes) | ‖v_perp‖ / ‖v_cond‖ (per denoising step) | "
            "angle v_cond, v_uncond (deg) | chunk ends on the named target at γ = 0 / 2 / 5 / 10 | "
            "distance to the target at γ = 0 / 10 | word swap moves the factual pick | v_uncond alone ends on the "
            "dominant | every request: ‖v_perp‖ / ‖v_cond‖; on the target at γ = 0 / 10 |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name, s in diag.items():
        for outcome in ("fail", "succeed"):
            g = s.get(outcome, {})
            first = g.get("first")
            if not first:
                continue
            steps = ", ".join(f"{v:.3f}" for v in first["perp_ratio_per_step"])
            rows.append(
                f"| {name} | {outcome}s ({g['episodes']}) | {first['perp_ratio_mean']:.3f} ({steps}) | "
                f"{first['angle_deg_mean']:.1f} | " + " / ".join(f"{100 * v:.0f}%" for v in first["on_target"].values())
                + f" | {first['end_to_target']['0']:.3f} / {first['end_to_target']['10']:.3f} | "
                f"{100 * first['swap_changes_pick']:.0f}% | {100 * first['uncond_on_dominant']:.0f}% | "
                f"{g['all']['perp_ratio_mean']:.3f}; {100 * g['all']['on_target']['0']:.0f}% / "
                f"{100 * g['all']['on_target']['10']:.0f}% ({g['all']['requests']}) |")
    n = ", ".join(f"{name} {s['episodes']}" for name, s in diag.items())
    return (f"**{key}** (conflict episodes: {n}; the first request of each unless said; "
            f"`{folder.relative_to(ROOT)}/`)\n\n"
            + "\n".join(rows) + f"\n\n![diagnosis {key}]({(folder / 'diagnosis.png').relative_to(ROOT)})")


def why_rows(cells: dict[str, tuple[dict, dict]]) -> list[dict]:
    """Per cell and fine-tune (with a diagnosis): what the unguided conflict episodes did, what OPG gained, and what
    the failing episodes' factual branch had for it to amplify (the first request of each, reach_diagnosis.py)."""
    out = []
    for key, (_, results) in cells.items():
        f = CONF / key / "diagnosis.json"
        if not f.is_file():
            continue
        diag = json.loads(f.read_text())
        for arm, res in results.items():
            none, opg = res["table"]["none"].get("conflict"), res["table"].get("opg", {}).get("conflict")
            fail = diag.get(arm, {}).get("fail", {})
            if not (none and opg and fail.get("first")):
                continue
            first, gamma = fail["first"], f"{res['gamma']:g}"
            failures, n = none["episodes"] - none["successes"], none["episodes"]
            # the points OPG could win if every failing episode ended where its chunks do; "net": over every
            # episode, what guidance moves off the target in the succeeding ones counts against it, as it does in
            # the measured gain
            shift = {(g, req): group_shift(diag[arm], g, gamma, req) / n
                     for g in ("fail", "succeed") for req in ("first", "all")}
            out.append({"cell": key, "arm": arm, "none": none["success"], "failures": failures,
                        "overridden": none["ended_on_dominant"] * n / max(failures, 1),
                        "opg": opg["vs_none"], "perp": first["perp_ratio_mean"], "angle": first["angle_deg_mean"],
                        "word": first["swap_changes_pick"], "on_target": first["on_target"], "gamma": gamma,
                        "recoverable": shift["fail", "first"], "recoverable_all": shift["fail", "all"],
                        "net": shift["fail", "first"] + shift["succeed", "first"],
                        "net_all": shift["fail", "all"] + shift["succeed", "all"]})
    return out


def group_shift(diag: dict, group: str, gamma: str, requests: str) -> float:
    """How many of a group's episodes (failing or succeeding unguided) guidance at gamma moves onto the named
    target, by where their chunks end (their first request, or every request's share), net of those it moves off."""
    g = diag.get(group, {})
    if not g.get(requests):
        return 0.0
    on = g[requests]["on_target"]
    return g["episodes"] * (on[gamma] - on["0"])


def why_md(cells: dict[str, tuple[dict, dict]]) -> str:
    import numpy as np

    rows = why_rows(cells)
    if not rows:
        return ""
    lines = ["| cell | model | conflict, none | its failures ending on the confounder's object | OPG's gain [95%] | "
             "failing episodes: ‖v_perp‖ / ‖v_cond‖, angle | word swap moves their pick | their first chunk on the "
             "named target at γ = 0 / benchmark γ / 10 | points their chunks recover at the benchmark γ: first "
             "request; every request | net of what it moves off target in the succeeding episodes: first; every |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        d, on = r["opg"], r["on_target"]
        lines.append(f"| {r['cell']} | {r['arm']} | {100 * r['none']:.1f} | {100 * r['overridden']:.0f}% of "
                     f"{r['failures']} | {100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}, "
                     f"{100 * d['ci95'][1]:+.1f}] | {r['perp']:.3f}, {r['angle']:.1f} | {100 * r['word']:.0f}% | "
                     f"{100 * on['0']:.0f}% / {100 * on[r['gamma']]:.0f}% / {100 * on['10']:.0f}% | "
                     f"{100 * r['recoverable']:+.1f}; {100 * r['recoverable_all']:+.1f} | "
                     f"{100 * r['net']:+.1f}; {100 * r['net_all']:+.1f} |")
    text = "\n".join(lines)
    if len(rows) >= 3:
        gain = np.array([r["opg"]["difference"] for r in rows])
        pairs = {"the first chunk's recovered points": [r["recoverable"] for r in rows],
                 "every request's": [r["recoverable_all"] for r in rows],
                 "the first chunk's net points (successes moved off target subtracted)": [r["net"] for r in rows],
                 "every request's net": [r["net_all"] for r in rows],
                 "the failing episodes' orthogonal share": [r["perp"] for r in rows],
                 "the share of failures ending on the confounder's object": [r["overridden"] for r in rows]}
        text += f"\n\nAcross these {len(rows)} rows, OPG's measured gain correlates (Pearson r) with " + "; ".join(
            f"{name} r = {np.corrcoef(gain, np.array(v))[0, 1]:+.2f}" for name, v in pairs.items()
            if np.ptp(v) > 0) + "."  # a figure the same in every row has no correlation
    return text


def confounders_md() -> str | None:
    if not CONF.is_dir():
        return None
    cells = {}
    for conf, seed in CELLS:
        folder = CONF / f"{conf}_s{seed}"
        cells[f"{conf}_s{seed}"] = cell_results(folder) if folder.is_dir() else ({}, {})
    evaluated = {k: v for k, v in cells.items() if v[1]}
    parts = ["### Across confounders and training seeds\n\n"
             "Each cell is one confounder and training seed, run end to end by `python bench/bench_confounders.py "
             "--root runs/confounders --cells place:0 size:1 brightness:1 place:1 --episodes 200 --save-every 100` "
             "and `... --cells brightness:0 --save-every 200` (size seed 0 is the run above). Where no stage-1 save "
             "is within 10 points of the 32.5% level, stage 1 is resumed from the save below the jump with ten finer "
             "saves up to the one above it, and stage 2 starts from the refined save nearest the level. The models "
             "are diagnosed by the driver's diag stage (`python bench/reach_diagnosis.py --ckpt CKPT --name NAME "
             "--episodes 200 --out runs/confounders/diag/CELL`), and collected here by `python "
             "bench/reach_report.py --collect-confounders runs/confounders` (records in `docs/reach/confounders/`). "
             "Success [95% Wilson] on 200 paired episodes, evaluation seed 7; the difference to `none` as above. "
             "A cell that did not finish is listed as not run.\n\n" + cells_md(cells)]
    if evaluated:
        plot_gains(evaluated, CONF / "gains.png")
        parts.append("Pooled over the evaluated cells (" + ", ".join(evaluated) + "); the last rows compare OPG with "
                     "CFG on the same episodes:\n\n" + pooled_md(evaluated)
                     + f"\n\n![every intervention against none, per cell and pooled]"
                       f"({(CONF / 'gains.png').relative_to(ROOT)})")
    variants = {f.name: cell_results(f) for f in sorted(CONF.glob("*_s[0-9]_*")) if f.is_dir()}
    if variants:
        parts.append("Stage 2 of a cell run another way: the same control, other fine-tunes, reported apart and not "
                     "pooled (the seed column carries the variant's name). `_init66`, `_init55`: from a later save "
                     "(`python bench/bench_confounders.py --root ROOT --cells CELL --init-probe 0.66` (or 0.55) on a "
                     "root whose "
                     "CELL/stage1 is the cell's own, collected by `python bench/reach_report.py "
                     "--collect-confounders ROOT --variant NAME`); `_init9`, `_init21`: the first runs of those "
                     "cells, from the unrefined save nearest the level (9.0% and 21.0%), before the protocol "
                     "refined such jumps.\n\n"
                     + cells_md(variants))
    diags = [diagnosis_md(CONF / k, k) for k in [*cells, *variants] if (CONF / k / "diagnosis.json").is_file()]
    if diags:
        parts.append("### What OPG has to work with (conflict episodes)\n\n" + "\n\n".join(diags))
    why = why_md({**evaluated, **variants})
    if why:
        parts.append("### Where OPG gains, and what the failing episodes carried (every diagnosed cell)\n\n" + why)
    return "\n\n".join(parts)


def report() -> str:
    models = {k: json.loads((DOCS / f"results_{k}.json").read_text())
              for k in MODELS if (DOCS / f"results_{k}.json").is_file()}
    if not models:
        raise SystemExit(f"reach_report: no results_*.json in {DOCS}")
    first = next(iter(models.values()))
    curves = {p.stem.removeprefix("probe_"): json.loads(p.read_text()) for p in sorted(DOCS.glob("probe_*.json"))}
    parts = [f"Measured on {first['device']} with {first['server_threads']} server thread(s), "
             f"{first['episodes_per_cell']} episodes per cell, evaluation seed {first['seed']}; "
             "every intervention runs "
             "the same episodes with the same per-request noise seeds, so each difference to `none` is paired "
             "(bootstrap over episodes; p from McNemar's exact test; **bold**: p < 0.05).",
             "### Calibration: the control\n\n" + calibration_md(first)]
    if curves:
        plot_probes(curves, DOCS / "probes.png")
        parts.append("![word-swap probe at every save](docs/reach/probes.png)")
    sweep_file = DOCS / "finetune_sweep.json"
    if sweep_file.is_file():
        parts.append("### Choosing the confounded fine-tune\n\n" + finetune_md(json.loads(sweep_file.read_text())))
    parts.append("### Table 3 at this scale\n\n" + table_md(models))
    more = {k: json.loads((DOCS / f"results_{k}_conflict600.json").read_text())
            for k in MODELS if (DOCS / f"results_{k}_conflict600.json").is_file()}
    if more:
        parts.append("### Where the differences are small: the conflict split at 600 episodes\n\n" + more_md(more))
    placements = {p.stem.removeprefix("results_"): json.loads(p.read_text())
                  for p in sorted(DOCS.glob("results_*_layers23_*.json"))}
    if placements:
        parts.append("### Both CCR placements, at layers 2 and 3 (where they differ)\n\n" + placements_md(placements))
    if any("gamma_sweep" in r for r in models.values()):
        plot_sweeps(models, DOCS / "sweeps.png")
        parts.append("### Figure 4 at this scale: the sweeps (conflict)\n\n![sweeps](docs/reach/sweeps.png)\n\n"
                     + sweeps_md(models))
    conf = confounders_md()
    if conf:
        parts.append(conf)
    from cofact_lab.reach_sweep_report import sweep_md  # bench/reach_sweep.py's records (docs/reach/sweep/)

    sweep = sweep_md()
    if sweep:
        parts.append(sweep)
    return "\n\n".join(parts) + "\n"


def collect(runs: list[str], choice: str | None) -> None:
    """Copy each training run's probes and loss curve into docs/reach (NAME=RUN_DIR), and list the fine-tunes
    (the runs that started from a checkpoint) in finetune_sweep.json, with their settings and every probe."""
    from cofact_lab.reach_train import LOSS_LINE, plot_curve

    sweep = {"runs": [], "choice": choice}
    for spec in runs:
        name, _, directory = spec.partition("=")
        run = Path(directory)
        log = (run / "train.log").read_text(errors="replace")
        setting = dict(re.findall(r"'(log_freq|optimizer_lr|steps)': ([0-9.e+-]+)", log))
        freq = int(setting.get("log_freq", 100))
        curve = [((i + 1) * freq, float(m.group(1))) for i, m in enumerate(LOSS_LINE.finditer(log))]
        probes = json.loads((run / "probe.json").read_text())
        (DOCS / f"probe_{name}.json").write_text(json.dumps(probes, indent=1) + "\n")
        (DOCS / f"loss_{name}.json").write_text(json.dumps({"curve": curve}) + "\n")
        plot_curve(curve, DOCS / f"loss_{name}.png", name)
        world = json.loads((run / "dataset" / "cofact_world.json").read_text())["world"]
        init = run / "init" / "cofact_world.json"
        if init.is_file():
            start = json.loads(init.read_text())
            loss_at = dict(curve)
            sweep["runs"].append({
                "name": name, "rate": world["confounder_rate"], "lr": float(setting.get("optimizer_lr", "nan")),
                "planned_steps": int(setting.get("steps", 0)), "init_steps": start.get("steps"),
                "init_probe": (start.get("probe") or {}).get("swap_changes_pick"),
                "training": "CCR + language dropout" if "'train_ccr': True" in log else "plain loss",
                "points": [{"step": int(k), "probe": v["swap_changes_pick"], "named": v["follows_instruction"],
                            "loss": loss_at.get(int(k), float("nan"))} for k, v in sorted(probes.items(),
                                                                                       key=lambda kv: int(kv[0]))]})
    (DOCS / "finetune_sweep.json").write_text(json.dumps(sweep, indent=1) + "\n")


def _portable(value, root: Path):
    """Paths under the run root made relative to it (bundled files name no path of the machine that built them)."""
    if isinstance(value, dict):
        return {k: _portable(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [_portable(v, root) for v in value]
    if isinstance(value, str) and value.startswith(str(root)):
        return str(Path(value).relative_to(root))
    return value


def probe_curves(name: str, record: dict) -> dict[str, dict]:
    """A cell's stage-1 probe curve (step -> probe) from its record, and its refinement's, where stage 1 was resumed
    between two saves with finer ones."""
    curves = {name: {str(s["step"]): s["probe"] for s in record.get("stage1_saves", [])}}
    if record.get("refined_saves"):
        curves[f"{name} refined"] = {str(s["step"]): s["probe"] for s in record["refined_saves"]}
    return curves


def collect_confounders(root: Path, variant: str | None = None) -> None:
    """Copy each cell's record, results and diagnosis from a bench_confounders.py root into docs/reach/confounders,
    and plot every cell's stage-1 probe curve (probes.png). `variant`: the root reruns stage 2 of existing cells
    another way (e.g. from another save); its cells go to CELL_VARIANT and are reported apart, not pooled."""
    import shutil

    root = root.resolve()
    CONF.mkdir(parents=True, exist_ok=True)
    curves = {}
    for cell in sorted(root.glob("*_s[0-9]*")):
        if not (cell / "cell.json").is_file():
            continue
        dest = CONF / (f"{cell.name}_{variant}" if variant else cell.name)
        dest.mkdir(exist_ok=True)
        record = _portable(json.loads((cell / "cell.json").read_text()), root)
        (dest / "cell.json").write_text(json.dumps(record, indent=1) + "\n")
        if not variant:  # a variant shares its cell's stage 1
            curves.update(probe_curves(cell.name, record))
        for arm in ARM_LABELS:
            f = cell / "eval" / arm / "results.json"
            if f.is_file():
                results = _portable(json.loads(f.read_text()), root)
                (dest / f"results_{arm}.json").write_text(json.dumps(results, indent=1) + "\n")
        for name in ("diagnosis.json", "diagnosis.png"):
            f = root / "diag" / cell.name / name
            if f.is_file():
                shutil.copy(f, dest / name)
    for name in ("diagnosis.json", "diagnosis.png"):  # cells whose models are not in the root (size seed 0)
        for f in (root / "diag").glob(f"*/{name}"):
            if (CONF / f.parent.name).is_dir() and not (root / f.parent.name / "cell.json").is_file():
                shutil.copy(f, CONF / f.parent.name / name)
    for f in CONF.glob("*/cell.json"):  # the cells recorded here but not in this root (run elsewhere or earlier)
        if f.parent.name not in curves and f.parent.name.count("_") == 1:
            curves.update(probe_curves(f.parent.name, json.loads(f.read_text())))
    if curves:
        plot_probes(curves, CONF / "probes.png")


def main() -> int:
    if "--collect" in sys.argv:
        i = sys.argv.index("--collect")
        choice = sys.argv[sys.argv.index("--choice") + 1] if "--choice" in sys.argv else None
        collect([a for a in sys.argv[i + 1:] if "=" in a], choice)
    if "--collect-confounders" in sys.argv:
        variant = sys.argv[sys.argv.index("--variant") + 1] if "--variant" in sys.argv else None
        collect_confounders(Path(sys.argv[sys.argv.index("--collect-confounders") + 1]), variant)
    md = report()
    (DOCS / "report.md").write_text(md)
    text = PAGE.read_text()
    pattern = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        print(f"reach_report: {PAGE.name} has no {BEGIN} ... {END} markers", file=sys.stderr)
        return 2
    page_md = md.replace("](docs/", "](")
    PAGE.write_text(pattern.sub(lambda _: f"{BEGIN}\n{page_md}{END}", text))
    print(f"wrote {DOCS / 'report.md'} and the benchmark section of {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
