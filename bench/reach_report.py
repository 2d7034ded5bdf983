"""Regenerate the reach benchmark's README tables and plots from the measured files in docs/reach/.

Inputs (each written by a command in the README's benchmark section):
  results_<model>.json   bench/bench_reach.py on each confounded model (with the control's calibration)
  probe_<run>.json       cofact-train-reach's probe at every save (probe.json of a run), one per training run
  finetune_sweep.json    which fine-tunes were tried and what their probes and conflict successes were
Outputs: docs/reach/report.md, the README between the reach-report markers, sweeps.png and probes.png.

    python bench/reach_report.py [--collect NAME=RUN_DIR ... [--choice TEXT]]
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs" / "reach"
README = ROOT / "README.md"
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
    return "\n\n".join(parts) + "\n"


def collect(runs: list[str], choice: str | None) -> None:
    """Copy each training run's probes and loss curve into docs/reach (NAME=RUN_DIR), and list the fine-tunes
    (the runs that started from a checkpoint) in finetune_sweep.json, with their settings and every probe."""
    sys.path.insert(0, str(ROOT / "sim_clients"))
    from cofact_sim.reach_train import LOSS_LINE, plot_curve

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


def main() -> int:
    if "--collect" in sys.argv:
        i = sys.argv.index("--collect")
        choice = sys.argv[sys.argv.index("--choice") + 1] if "--choice" in sys.argv else None
        collect([a for a in sys.argv[i + 1:] if "=" in a], choice)
    md = report()
    (DOCS / "report.md").write_text(md)
    text = README.read_text()
    pattern = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        print(f"reach_report: README has no {BEGIN} ... {END} markers", file=sys.stderr)
        return 2
    README.write_text(pattern.sub(lambda _: f"{BEGIN}\n{md}{END}", text))
    print(f"wrote {DOCS / 'report.md'} and the README's reach section")
    return 0


if __name__ == "__main__":
    sys.exit(main())
