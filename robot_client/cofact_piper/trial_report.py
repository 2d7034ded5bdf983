"""The trial series' report: success per task x condition x mode with Wilson intervals (done trials only;
aborted ones are counted apart, never as failures), paired comparisons of each mode against the first on
the trials that share a set-up (same task, condition and half-block), and a plot in the paper's figure's
shape (bars per task, one colour per mode, one panel per condition, 95% intervals).

A row is a mode at one parameter set: the mode, gamma and beta the server applied (a record's `applied`, else
what it sent), so trials of one mode name run at other parameters (a server that applied something else) are a
row of their own, labelled with what they were, never merged."""

from __future__ import annotations

import json
from pathlib import Path

from cofact_client.paired_stats import paired_difference, wilson


def latest(records: list[dict]) -> list[dict]:
    """The last record of every trial, each with its `arm`: its mode's name, or the name with the intervention it
    was where its applied parameters are not the name's."""
    from cofact_client.vocabulary import intervention_label

    out = []
    for r in {r["index"]: r for r in records}.values():
        params = r.get("applied") or r.get("cofact")
        label = intervention_label(params.get("mode"), params.get("gamma"), params.get("beta")) if params else None
        out.append({**r, "arm": r["mode"] if label in (None, r["mode"]) else f"{r['mode']}: {label}",
                    "parameters": params})
    return out


def summarize(plan: list[dict], records: list[dict], modes: list[str], conditions: list[str] | None = None) -> dict:
    """`conditions`: their order in the report (default: as they first appear in the plan)."""
    recs = latest(records)
    done = [r for r in recs if r["status"] == "done"]
    cells, comparisons = [], []
    conditions = conditions or list(dict.fromkeys(t["condition"] for t in plan))
    tasks = list(dict.fromkeys(t["task"] for t in plan))
    keys = [(task, condition) for task in tasks for condition in conditions]
    for task, condition in keys:
        arms = []  # each mode's rows, in the modes' order
        for mode in modes:
            seen = list(dict.fromkeys(r["arm"] for r in recs if r["mode"] == mode
                                      and (r["task"], r["condition"]) == (task, condition)))
            arms += [(mode, arm) for arm in seen or [mode]]
        for mode, arm in arms:
            rows = [r for r in done if (r["task"], r["condition"], r["arm"]) == (task, condition, arm)]
            planned = sum(1 for t in plan if (t["task"], t["condition"], t["mode"]) == (task, condition, mode))
            k, n = sum(r["success"] for r in rows), len(rows)
            lo, hi = wilson(k, n)
            aborted = sum(1 for r in recs if r["status"] == "aborted"
                          and (r["task"], r["condition"], r["arm"]) == (task, condition, arm))
            params = next((r["parameters"] for r in recs if (r["task"], r["condition"], r["arm"]) ==
                           (task, condition, arm)), None)
            cells.append({"task": task, "condition": condition, "mode": arm, "parameters": params, "trials": n,
                          "planned": planned, "successes": k, "success_rate": k / n if n else None,
                          "wilson95": [lo, hi] if n else None, "aborted": aborted,
                          "limited_commands": sum(r.get("limited_commands", 0) for r in rows),
                          "latency_ms_mean": _mean([r.get("latency_ms_mean") for r in rows]),
                          "seam_mean": _mean([r.get("seam_mean") for r in rows])})
        first = arms[0][1]
        for _, arm in arms[1:]:
            a = _by_pair(done, task, condition, first)
            b = _by_pair(done, task, condition, arm)
            if set(a) & set(b):
                d = paired_difference(a, b)
                comparisons.append({"task": task, "condition": condition, "a": first, "b": arm, "pairs": d.episodes,
                                    "difference": d.difference, "ci95": list(d.ci95), "only_a": d.only_a,
                                    "only_b": d.only_b, "mcnemar_p": d.p_value})
    return {"trials_planned": len(plan), "trials_done": len(done),
            "trials_aborted": sum(1 for r in recs if r["status"] == "aborted"), "cells": cells,
            "paired": comparisons}


def _by_pair(done: list[dict], task: str, condition: str, arm: str) -> dict[str, bool]:
    return {r["pair"]: r["success"] for r in done if (r["task"], r["condition"], r["arm"]) == (task, condition, arm)}


def _mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def table(summary: dict) -> str:
    lines = [f"{'task':>5} {'condition':>9} {'mode':>10} {'success':>8} {'95% Wilson':>14} {'n':>4} {'aborted':>7}"
             "  parameters applied"]
    for c in summary["cells"]:
        rate = "-" if c["success_rate"] is None else f"{100 * c['success_rate']:.0f}%"
        ci = "-" if c["wilson95"] is None else f"[{100 * c['wilson95'][0]:.0f}, {100 * c['wilson95'][1]:.0f}]%"
        p = c.get("parameters") or {}
        applied = ", ".join(f"{k} {p[k]:g}" if isinstance(p[k], float) else f"{k} {p[k]}" for k in p) or "unknown"
        lines.append(f"{c['task']:>5} {c['condition']:>9} {c['mode']:>10} {rate:>8} {ci:>14} {c['trials']:>4} "
                     f"{c['aborted']:>7}  {applied}")
    for p in summary["paired"]:
        lines.append(f"paired {p['task']}/{p['condition']}: {p['b']} - {p['a']} = {100 * p['difference']:+.0f} points "
                     f"[{100 * p['ci95'][0]:+.0f}, {100 * p['ci95'][1]:+.0f}] over {p['pairs']} pairs, McNemar p = "
                     f"{p['mcnemar_p']:.2g}")
    return "\n".join(lines)


def plot(summary: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = summary["cells"]
    conditions = list(dict.fromkeys(c["condition"] for c in cells))
    tasks = list(dict.fromkeys(c["task"] for c in cells))
    modes = list(dict.fromkeys(c["mode"] for c in cells))
    fig, axes = plt.subplots(1, len(conditions), figsize=(1.6 + 1.8 * len(tasks) * len(conditions), 3.4),
                             sharey=True, squeeze=False)
    width = 0.8 / len(modes)
    for ax, condition in zip(axes[0], conditions, strict=True):
        for j, mode in enumerate(modes):
            xs, ys, errs, labels = [], [], [[], []], []
            for i, task in enumerate(tasks):
                c = next((c for c in cells if (c["task"], c["condition"], c["mode"]) == (task, condition, mode)),
                         None)
                if c is None:  # a parameter set that ran in another task or condition only
                    continue
                rate = c["success_rate"] or 0.0
                lo, hi = c["wilson95"] or (0.0, 0.0)
                xs.append(i + (j - (len(modes) - 1) / 2) * width)
                ys.append(100 * rate)
                errs[0].append(100 * (rate - lo))
                errs[1].append(100 * (hi - rate))
                labels.append(f"{c['successes']}/{c['trials']}")
            bars = ax.bar(xs, ys, width, yerr=errs, capsize=3, label=mode)
            for bar, text in zip(bars, labels, strict=True):
                ax.annotate(text, (bar.get_x() + bar.get_width() / 2, 2), ha="center", fontsize=7,
                            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
        ax.set_xticks(range(len(tasks)), [f"task {t}" for t in tasks])
        ax.set_title(condition)
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("success rate (%), 95% Wilson")
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, loc="lower center", ncol=len(modes), frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(out: Path, plan: list[dict], records: list[dict], modes: list[str], title: str,
                 conditions: list[str] | None = None) -> dict:
    summary = summarize(plan, records, modes, conditions)
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    (out / "report.txt").write_text(table(summary) + "\n")
    if summary["trials_done"]:
        plot(summary, out / "report.png", title)
    return summary
