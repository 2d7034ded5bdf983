"""The guidance sweep's section of the benchmark report (bench/reach_report.py calls sweep_md), from the records
bench/reach_sweep.py --collect wrote to docs/reach/sweep/ (cells.jsonl) and bench/reach_ccr_premise.py's
premise_NAME.json files: success against gamma per mode (tables and plots, per evaluation seed and pooled), each
mode's best gamma, the gamma range over which it stays above none, OPG minus CFG at each gamma, the
out-of-distribution figures, CCR over beta, and what CCR's basis spans."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

SWEEP = Path(__file__).resolve().parents[2] / "docs" / "reach" / "sweep"
MODEL_LABELS = {"reach-plain": "pi0.5 fine-tune (plain loss; bundled `reach-plain`)",
                "reach": "CofactVLA fine-tune (CCR + language dropout; bundled `reach`)"}
PREMISE_MODELS = {"plain": "reach-plain", "cofact": "reach"}
SPLITS = ("conflict", "aligned")
GUIDANCE = ("opg", "cfg", "add", "sub", "opg+ccr")
BETA0_MODES = ("opg", "cfg", "add", "sub")
POOLED = "pooled"


def load(folder: Path = SWEEP) -> list[dict]:
    path = folder / "cells.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def outcomes(cell: dict) -> dict[int, bool]:
    return {i: c == "1" for i, c in enumerate(cell["outcomes"])}


class Sweep:
    """The collected cells, indexed by (model, seed, split, label, gamma, beta)."""

    def __init__(self, cells: list[dict]):
        self.cells = {(c["model"], c["seed"], c["split"], c["label"], c["gamma"], c["beta"]): c for c in cells}
        self.models = [m for m in MODEL_LABELS if any(k[0] == m for k in self.cells)]
        self.models += sorted({k[0] for k in self.cells} - set(self.models))
        self.seeds = sorted({k[1] for k in self.cells})

    def get(self, model, seed, split, label, gamma, beta):
        if label == "none":
            gamma, beta = 0.0, 0.0
        return self.cells.get((model, seed, split, label, float(gamma), float(beta)))

    def gammas(self, model, split, label, beta=0.0) -> list[float]:
        return sorted({k[4] for k in self.cells if k[0] == model and k[2] == split and k[3] == label
                       and k[5] == beta})

    def seeds_of(self, model, split, label, gamma, beta) -> list[int]:
        """The evaluation seeds at which both this arm and none ran."""
        return [s for s in self.seeds if self.get(model, s, split, label, gamma, beta)
                and self.get(model, s, split, "none", 0, 0)]

    def against(self, model, split, label, gamma, beta, seed, base=("none", 0.0, 0.0)):
        """(difference, interval, p, episodes) of an arm against `base` on the same episodes: one seed's paired
        test, or (seed = POOLED) pooled over every seed where both ran, stratified by seed."""
        from cofact_client.paired_stats import paired_difference, stratified_difference

        seeds = self.seeds if seed == POOLED else [seed]
        pairs = [(outcomes(b), outcomes(a)) for s in seeds
                 if (a := self.get(model, s, split, label, gamma, beta)) and (b := self.get(model, s, split, *base))]
        if not pairs:
            return None
        if seed != POOLED:
            d = paired_difference(*pairs[0])
            return d.difference, d.ci95, d.p_value, d.episodes
        d = stratified_difference(pairs)
        return d.difference, d.ci95, d.p_value, d.episodes

    def success(self, model, split, label, gamma, beta, seed):
        """(successes, episodes) at one seed or pooled over seeds (None where nothing ran)."""
        seeds = self.seeds if seed == POOLED else [seed]
        got = [c for s in seeds if (c := self.get(model, s, split, label, gamma, beta))]
        if not got or (seed == POOLED and len(got) < len(self.seeds_of(model, split, "none", 0, 0))):
            return None
        return sum(c["successes"] for c in got), sum(c["episodes"] for c in got)


def diff_md(d, bold=True) -> str:
    if d is None:
        return ""
    diff, ci, p, _ = d
    mark = "**" if bold and p < 0.05 else ""
    return f"{mark}{100 * diff:+.1f}{mark} [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}] (p={p:.2g})"


def short_diff(d) -> str:
    if d is None:
        return ""
    diff, _, p, _ = d
    mark = "**" if p < 0.05 else ""
    return f"{mark}{100 * diff:+.1f}{mark}"


def rate(sk) -> str:
    if sk is None:
        return "not run"
    from cofact_client.paired_stats import wilson

    k, n = sk
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def sweep_commands(sw: Sweep) -> str:
    """The driver commands that made the collected cells: seeds grouped by the tiers they ran."""
    from cofact_lab.reach_sweep import TIERS, tier_arms

    by_tiers: dict[tuple, list[int]] = defaultdict(list)
    for seed in sw.seeds:
        ran = tuple(t for t in TIERS if any(k[1] == seed and (k[3], k[4], k[5]) == (a.label, a.gamma, a.beta)
                                            for a in tier_arms(t) if a.label != "none" for k in sw.cells))
        by_tiers[ran].append(seed)
    return " and ".join(f"`python bench/reach_sweep.py --root RUNS --seeds {' '.join(map(str, seeds))} --tiers "
                        f"{' '.join(tiers)}`" for tiers, seeds in by_tiers.items())


def seed_tag(seed) -> str:
    return "pooled over seeds" if seed == POOLED else f"seed {seed}"


def seed_views(sw: Sweep) -> list:
    return sw.seeds + ([POOLED] if len(sw.seeds) > 1 else [])


def gamma_table(sw: Sweep, model: str, split: str, seed) -> str:
    """Success at every gamma per mode; beside it the difference to none (bold: p < 0.05)."""
    gammas = sorted({g for m in GUIDANCE for g in sw.gammas(model, split, m, 0.0 if m != "opg+ccr" else 0.15)})
    rows = ["| mode | " + " | ".join(f"γ = {g:g}" for g in gammas) + " |", "|---|" + "---|" * len(gammas)]
    none = sw.success(model, split, "none", 0, 0, seed)
    rows.append("| none | " + " | ".join(rate(none) if g == gammas[0] else "" for g in gammas) + " |")
    for mode in GUIDANCE:
        beta = 0.15 if mode == "opg+ccr" else 0.0
        parts = []
        for g in gammas:
            sk = sw.success(model, split, mode, g, beta, seed)
            d = sw.against(model, split, mode, g, beta, seed) if sk else None
            parts.append("" if sk is None else f"{100 * sk[0] / sk[1]:.1f} ({short_diff(d)})")
        if any(parts):
            name = f"{mode} (β = {beta:g})" if beta else mode
            rows.append(f"| {name} | " + " | ".join(parts) + " |")
    return "\n".join(rows)


def best_and_range(sw: Sweep, model: str, split: str, mode: str, seed, beta: float = 0.0) -> dict | None:
    """The mode's best gamma (highest success; the smallest such gamma on ties), the runs of consecutive tested
    gammas over which its success stays above none's, and the widest of them (on ties the one holding the best)."""
    none = sw.success(model, split, "none", 0, 0, seed)
    # gamma 0 of cfg is the instruction removed and gamma 1 is none: neither is guidance
    tested = [g for g in sw.gammas(model, split, mode, beta) if g > (1.0 if mode == "cfg" else 0.0)]
    points = [(g, sk) for g in tested if (sk := sw.success(model, split, mode, g, beta, seed))]
    if none is None or not points:
        return None
    base = none[0] / none[1]
    rates = [sk[0] / sk[1] for _, sk in points]
    best = max(range(len(points)), key=lambda i: (rates[i], -points[i][0]))
    runs, start = [], None
    for i, r in enumerate(rates + [base]):  # the sentinel closes the last run
        if r > base and i < len(rates) and start is None:
            start = i
        elif (r <= base or i == len(rates)) and start is not None:
            runs.append((start, i - 1))
            start = None
    widest = max(runs, key=lambda r: (points[r[1]][0] - points[r[0]][0], r[0] <= best <= r[1]), default=None)
    return {"gamma": points[best][0], "success": points[best][1], "vs_none": sw.against(model, split, mode,
                                                                                        points[best][0], beta, seed),
            "runs": [(points[a][0], points[b][0]) for a, b in runs],
            "range": (points[widest[0]][0], points[widest[1]][0]) if widest else None,
            "significant": [g for g, _ in points if (d := sw.against(model, split, mode, g, beta, seed))
                            and d[0] > 0 and d[2] < 0.05]}


def best_md(sw: Sweep, seed) -> str:
    rows = ["| model | split | mode | best γ | success there | against none | tested γ above none (widest run) | "
            "γ with p < 0.05 above none |", "|---|---|---|---|---|---|---|---|"]
    for model in sw.models:
        for split in SPLITS:
            for mode in GUIDANCE:
                beta = 0.15 if mode == "opg+ccr" else 0.0
                b = best_and_range(sw, model, split, mode, seed, beta)
                if b is None:
                    continue
                runs = ", ".join(f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}" for lo, hi in b["runs"])
                rng = (f"{runs} (widest {b['range'][1] - b['range'][0]:g})" if b["range"] else "none above")
                sig = ", ".join(f"{g:g}" for g in b["significant"]) or "none"
                rows.append(f"| {MODEL_LABELS.get(model, model)} | {split} | {mode} | {b['gamma']:g} | "
                            f"{rate(b['success'])} | {diff_md(b['vs_none'])} | {rng} | {sig} |")
    return "\n".join(rows)


def opg_cfg_md(sw: Sweep, seed) -> str:
    """OPG minus CFG on the same episodes at each gamma both ran (beta 0)."""
    rows = ["| model | split | " + " | ".join(f"γ = {g:g}" for g in (0.5, 1, 2, 3, 5, 7, 10)) + " |",
            "|---|---|" + "---|" * 7]
    for model in sw.models:
        for split in SPLITS:
            parts = [diff_md(sw.against(model, split, "opg", g, 0.0, seed, base=("cfg", float(g), 0.0)))
                     for g in (0.5, 1, 2, 3, 5, 7, 10)]
            if any(parts):
                rows.append(f"| {MODEL_LABELS.get(model, model)} | {split} | " + " | ".join(parts) + " |")
    return "\n".join(rows)


def ood_md(sw: Sweep, model: str, seed: int) -> str:
    """What 'out of distribution' is here, per mode and gamma (one seed)."""
    rows = ["| mode | γ | conflict: success | actions outside the training range | mean distance outside (x 1e-3) | "
            "seam | jerk (3rd difference) | ended on no object | ended on the confounder's object | "
            "aligned: success | outside the range | ended on no object |", "|---|---|" + "---|" * 10]

    def f(v, scale=100, digits=1, unit=""):
        return "" if v is None else f"{scale * v:.{digits}f}{unit}"

    arms = [("none", 0.0, 0.0)] + [(m, g, 0.0) for m in BETA0_MODES for g in sw.gammas(model, "conflict", m)]
    for label, g, beta in arms:
        c = sw.get(model, seed, "conflict", label, g, beta)
        a = sw.get(model, seed, "aligned", label, g, beta)
        if c is None and a is None:
            continue
        cc, aa = c or {}, a or {}
        rows.append(f"| {label} | {g:g} | {f(cc.get('success'))} | "
                    f"{f(cc.get('actions_outside_training_range'), unit='%')} | "
                    f"{f(cc.get('mean_distance_outside'), 1000, 2)} | {f(cc.get('seam_mean'), 1, 3)} | "
                    f"{f(cc.get('jerk3_mean'), 1, 3)} | {f(cc.get('ended_on_no_object'), unit='%')} | "
                    f"{f(cc.get('ended_on_dominant'), unit='%')} | {f(aa.get('success'))} | "
                    f"{f(aa.get('actions_outside_training_range'), unit='%')} | "
                    f"{f(aa.get('ended_on_no_object'), unit='%')} |")
    return "\n".join(rows)


def ccr_md(sw: Sweep, seed) -> str:
    """CCR over beta, alone (mode none) and under OPG at gamma 2; beta 0 is none and opg at gamma 2."""
    rows = ["| model | split | arm | β = 0 | β = 0.15 | β = 0.5 | β = 1 | outcomes changed by β = 1 |",
            "|---|---|---|---|---|---|---|---|"]
    for model in sw.models:
        for split in SPLITS:
            for label, gamma, zero in (("ccr", 0.0, ("none", 0.0, 0.0)), ("opg+ccr", 2.0, ("opg", 2.0, 0.0))):
                parts = []
                for beta in (0.0, 0.15, 0.5, 1.0):
                    arm = zero if beta == 0 else (label, gamma, beta)
                    sk = sw.success(model, split, *arm, seed)
                    d = sw.against(model, split, *arm, seed) if sk and arm[0] != "none" else None
                    parts.append("" if sk is None else f"{rate(sk)} {short_diff(d)}".strip())
                d1 = sw.against(model, split, label, gamma, 1.0, seed, base=zero)
                changed = "" if d1 is None else _changed(sw, model, split, (label, gamma, 1.0), zero, seed)
                if any(parts[1:]):
                    name = "ccr (mode none)" if label == "ccr" else "opg+ccr (γ = 2)"
                    rows.append(f"| {MODEL_LABELS.get(model, model)} | {split} | {name} | " + " | ".join(parts)
                                + f" | {changed} |")
    return "\n".join(rows)


def _changed(sw: Sweep, model, split, arm, base, seed) -> str:
    seeds = sw.seeds if seed == POOLED else [seed]
    n = k = 0
    for s in seeds:
        a, b = sw.get(model, s, split, *arm), sw.get(model, s, split, *base)
        if a and b:
            n += len(a["outcomes"])
            k += sum(x != y for x, y in zip(a["outcomes"], b["outcomes"]))
    return f"{k} of {n}"


def premise_md(folder: Path = SWEEP) -> str | None:
    files = sorted(folder.glob("premise_*.json"))
    if not files:
        return None
    out = []
    for path in files:
        r = json.loads(path.read_text())
        name = MODEL_LABELS.get(PREMISE_MODELS.get(path.stem.removeprefix("premise_"), r["checkpoint"]),
                                r["checkpoint"])
        rows = [f"**{name}** ({sum(r['scenes'].values())} scenes, the two labels agreeing in "
                f"{100 * r['labels_agree']:.0f}%; CCR's default: layer(s) {r['default_layers']}, top_k "
                f"{r['default_top_k']} of {r['head_dim']}, {r['placement']} placement)", "",
                "| layer | top_k | K/V | kept directions | K/V energy in U_bias | confounder probe: accuracy / share "
                "in U_bias | target probe: accuracy / share in U_bias | a random direction's share | action change per "
                "unit β (β = 0.15, β = 1) | picks changed at β = 1 |", "|---|---|---|---|---|---|---|---|---|---|"]
        for row in r["rows"]:
            for kind in ("K", "V"):
                k = row[kind]
                act = (f"{row['action_change_per_beta_0.15']:.4f}, {row['action_change_per_beta_1']:.4f}"
                       if kind == "K" else "")
                picks = f"{100 * row['picks_changed_at_beta_1']:.1f}%" if kind == "K" else ""
                rows.append(f"| {row['layer']} | {row['top_k']} | {kind} | {k['kept_directions']:.2f} | "
                            f"{100 * k['energy_in_basis']:.1f}% | {100 * k['confounder_probe_accuracy']:.0f}% / "
                            f"{100 * k['confounder_share_in_basis']:.1f}% | {100 * k['target_probe_accuracy']:.0f}% / "
                            f"{100 * k['target_share_in_basis']:.1f}% | {100 * k['random_direction_share']:.1f}% | "
                            f"{act} | {picks} |")
        out.append("\n".join(rows))
    return "\n\n".join(out)


def plot_gamma(sw: Sweep, seed, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(sw.models), len(SPLITS), figsize=(10, 3.4 * len(sw.models)), squeeze=False)
    for i, model in enumerate(sw.models):
        for j, split in enumerate(SPLITS):
            ax = axes[i][j]
            none = sw.success(model, split, "none", 0, 0, seed)
            if none:
                ax.axhline(100 * none[0] / none[1], color="grey", ls="--", lw=1, label="none")
            for mode in GUIDANCE:
                beta = 0.15 if mode == "opg+ccr" else 0.0
                pts = [(g, sk) for g in sw.gammas(model, split, mode, beta)
                       if (sk := sw.success(model, split, mode, g, beta, seed))]
                if not pts:
                    continue
                from cofact_client.paired_stats import wilson

                xs = [g for g, _ in pts]
                ys = [100 * k / n for _, (k, n) in pts]
                ci = [wilson(k, n) for _, (k, n) in pts]
                err = [[y - 100 * lo for y, (lo, _) in zip(ys, ci)], [100 * hi - y for y, (_, hi) in zip(ys, ci)]]
                ax.errorbar(xs, ys, yerr=err, marker="o", ms=3, capsize=2, lw=1,
                            label=f"{mode} (β = {beta:g})" if beta else mode)
            ax.set(title=f"{model}, {split}, {seed_tag(seed)}", xlabel="γ", ylabel="success (%), 95% Wilson CI")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_md(folder: Path = SWEEP) -> str | None:
    """The section, or None when nothing has been collected."""
    sw = Sweep(load(folder))
    premise = premise_md(folder)
    if not sw.cells and premise is None:
        return None
    parts = ["### Guidance at every scale: γ from 0 to 10 on the bundled size seed-0 models"]
    if sw.cells:
        per_cell = sorted({c["episodes"] for c in sw.cells.values()})
        parts.append(
            f"{sweep_commands(sw)} (then `--collect`; records in `docs/reach/sweep/cells.jsonl`): "
            f"{'/'.join(map(str, per_cell))} paired episodes a cell, "
            f"evaluation seed(s) {', '.join(map(str, sw.seeds))}, one server thread; γ and β sent explicitly in every "
            "request (`none` is mode none, γ 0, β 0). The conventions are the engine's: opg, add and sub are "
            "v_cond + γ · direction (γ 0 is none); cfg is v_uncond + γ (v_cond - v_uncond) (γ 1 is none, γ 0 the "
            "instruction removed), so at one γ CFG's step beyond v_cond is (γ - 1) (v_cond - v_uncond). Each entry: "
            "success, and in brackets its paired difference to none (**bold**: p < 0.05, exact McNemar).")
        for seed in seed_views(sw):
            path = folder / f"gamma_{'pooled' if seed == POOLED else f's{seed}'}.png"
            plot_gamma(sw, seed, path)
            parts.append(f"#### Success against γ, {seed_tag(seed)}\n\n![success against gamma, {seed_tag(seed)}]"
                         f"(docs/reach/sweep/{path.name})")
            for model in sw.models:
                for split in SPLITS:
                    if sw.success(model, split, "none", 0, 0, seed) is None:
                        continue
                    parts.append(f"**{MODEL_LABELS.get(model, model)}, {split}, {seed_tag(seed)}**\n\n"
                                 + gamma_table(sw, model, split, seed))
            parts.append(f"Each mode's best γ, {seed_tag(seed)} (cfg from γ 2: its γ 1 is none):\n\n"
                         + best_md(sw, seed))
            parts.append(f"OPG minus CFG on the same episodes at each γ, {seed_tag(seed)} (β 0; bootstrap 95% "
                         "interval, exact McNemar p" + ("; pooled: stratified by seed" if seed == POOLED else "")
                         + "; at γ ≤ 1 CFG interpolates toward the instruction-free velocity, so only γ > 1 compares "
                         "two extrapolations):\n\n" + opg_cfg_md(sw, seed))
        for model in sw.models:
            for seed in sw.seeds:
                parts.append(f"**Out of distribution: {MODEL_LABELS.get(model, model)}, seed {seed}.** The training "
                             "data's action range is the checkpoint's own statistics (every frame's min and max, per "
                             "coordinate); the seam is the jump where a new chunk takes over; ending on no object: "
                             "farther than the success radius (0.1) from every object.\n\n" + ood_md(sw, model, seed))
        ccr = [ccr_md(sw, seed) for seed in seed_views(sw)]
        if any(c.count("\n") > 1 for c in ccr):
            parts.append("#### CCR over its range (β), alone and under OPG at γ 2\n\n"
                         + "\n\n".join(f"{seed_tag(s)}:\n\n{c}" for s, c in zip(seed_views(sw), ccr)
                                       if c.count("\n") > 1))
    if sw.cells:
        parts.append(not_run_md(sw))
    if premise:
        parts.append("#### CCR's premise: what U_bias spans (`python bench/reach_ccr_premise.py --ckpt reach-plain "
                     "--name plain --ckpt reach --name cofact --out docs/reach/sweep`)\n\n" + premise)
    return "\n\n".join(parts)


def not_run(sw: Sweep, expected: list) -> list:
    """The planned cells with no record (for the closing note)."""
    have = defaultdict(set)
    for k in sw.cells:
        have[k[:3]].add(k[3:])
    return [c for c in expected if (c.model, c.seed, c.split) not in have
            or (c.arm.label, c.arm.gamma, c.arm.beta) not in have[(c.model, c.seed, c.split)]]


def not_run_md(sw: Sweep) -> str:
    """The cells bench/reach_sweep.py plans (every tier, seed 7 and every seed collected) that have no record."""
    from cofact_lab.reach_sweep import MODELS, TIERS, plan

    missing = not_run(sw, plan(list(MODELS), sorted({7, *sw.seeds}), list(SPLITS), list(TIERS)))
    seeds = sorted({7, *sw.seeds})
    others = (f"Evaluation seeds other than {', '.join(map(str, seeds))} were not run. The sweep on the other "
              "confounder cells (size seed 1, brightness and place x 2 seeds; their models are not "
              "bundled) was not run.")
    if not missing:
        return f"Every planned cell of evaluation seed(s) {', '.join(map(str, seeds))} ran. " + others
    groups = defaultdict(list)
    for c in missing:
        groups[(c.model, c.seed, c.split, c.arm.label)].append(c.arm)
    lines = [f"- {model}, seed {seed}, {split}: {label} at "
             + ", ".join(f"γ {a.gamma:g} β {a.beta:g}" for a in arms) for (model, seed, split, label), arms in
             sorted(groups.items())]
    return ("Not run this round (planned by `bench/reach_sweep.py`, no record):\n\n" + "\n".join(lines) + "\n\n"
            + others)
