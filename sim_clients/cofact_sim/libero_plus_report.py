"""LIBERO-Plus results in the shape of the paper's table 2: one row per intervention (the parameters the server
applied, mode, gamma and beta, named by cofact_client.vocabulary.intervention_label: none, cfg, opg, opg+ccr, ...,
or the values where they are no preset's; two parameter sets are never one row), one column per dimension and
Total, each a success rate with its 95% Wilson interval; beside each row but none, its paired difference to none
over the tasks both ran (bootstrap interval, McNemar's exact p). Reads any number of `cofact-client libero --plus`
runs (one per intervention, or several in one), writes table2.json and table2.png:

    python -m cofact_sim.libero_plus_report out/plus_none out/plus_opg out/plus_opg_ccr --out out/plus_table2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from cofact_client.paired_stats import paired_difference, wilson
from cofact_client.vocabulary import PARAMETERS, intervention_label
from cofact_sim.episode_log import SETTINGS_FILE
from cofact_sim.libero_plus import DIMENSIONS, PUBLISHED

COLUMNS = (*DIMENSIONS, "total")
# The paper's table 2 row for its method and for pi0 (LIBERO-Plus, zero-shot, success %): where a user's rows
# are set beside; pi0's is also LIBERO-plus's own leaderboard row.
PAPER_ROWS = {"CofactVLA (paper)": {"total": 69.1}, "pi0 (paper; LIBERO-plus leaderboard)":
              {"camera": 13.8, "robot": 6.0, "language": 58.8, "light": 85.0, "background": 81.4, "noise": 79.0,
               "layout": 68.9, "total": 53.6}}


def load_records(runs: list[Path]) -> list[dict[str, Any]]:
    """The LIBERO-Plus episodes of the runs' logs, each with its `row`: the intervention its parameters are (the
    server's applied mode, gamma and beta; for an episode that ended before any reply, its run's settings.json).
    The last record of each (row, task) across the runs is kept."""
    latest: dict[tuple, dict] = {}
    for run in runs:
        log = run / "episodes.jsonl"
        if not log.is_file():
            raise ValueError(f"{run}: no episodes.jsonl (not a cofact-client libero output folder)")
        records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        for r in with_rows([r for r in records if r.get("plus")], run):
            latest[(r["row"], r["plus"], r["plus_task"])] = r
    if not latest:
        raise ValueError(f"no LIBERO-Plus episodes in {', '.join(map(str, runs))} (run cofact-client libero --plus)")
    return list(latest.values())


def with_rows(records: list[dict[str, Any]], run: Path) -> list[dict[str, Any]]:
    """The records, each with its parameters (the applied ones, else its run's settings.json) and its `row`."""
    settings = run_settings(run)
    out = []
    for r in records:
        params = {k: r[k] if r.get(k) is not None else settings.get(k) for k in PARAMETERS}
        out.append({**r, **params, "row": intervention_label(params["mode"], params["gamma"], params["beta"])})
    return out


def run_settings(run: Path) -> dict[str, Any]:
    """The run's settings.json (what the client recorded as deciding its results); {} for a run without one."""
    settings_file = Path(run) / SETTINGS_FILE
    return json.loads(settings_file.read_text()) if settings_file.is_file() else {}


def row_of(record: dict[str, Any]) -> str:
    return record.get("row") or intervention_label(record.get("mode"), record.get("gamma"), record.get("beta"))


def table(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Rows by intervention (row_of: the applied parameters), each with its mode, gamma and beta."""
    by_row: dict[str, dict[str, dict[str, bool]]] = {}
    params: dict[str, dict[str, Any]] = {}
    for r in records:
        name = row_of(r)
        by_row.setdefault(name, {}).setdefault(r["plus"], {})[r["plus_task"]] = bool(r["success"])
        params[name] = {k: r.get(k) for k in PARAMETERS}
    rows: dict[str, Any] = {}
    for name, dims in sorted(by_row.items(), key=lambda kv: (kv[0] != "none", kv[0])):
        row: dict[str, Any] = {"parameters": params[name]}
        for col in COLUMNS:
            outcomes = [s for d, tasks in dims.items() if col in ("total", d) for s in tasks.values()]
            if outcomes:
                k, n = sum(outcomes), len(outcomes)
                row[col] = {"rate": k / n, "successes": k, "episodes": n, "ci95": list(wilson(k, n))}
        if name != "none" and "none" in by_row:
            row["paired_to_none"] = {}
            for col in COLUMNS:
                a = {(d, t): s for d, tasks in by_row["none"].items() if col in ("total", d) for t, s in tasks.items()}
                b = {(d, t): s for d, tasks in dims.items() if col in ("total", d) for t, s in tasks.items()}
                if set(a) & set(b):
                    keyed_a = {i: a[k] for i, k in enumerate(sorted(set(a) & set(b)))}
                    keyed_b = {i: b[k] for i, k in enumerate(sorted(set(a) & set(b)))}
                    diff = paired_difference(keyed_a, keyed_b)
                    row["paired_to_none"][col] = {"difference": diff.difference, "ci95": list(diff.ci95),
                                                  "tasks": diff.episodes, "mcnemar_p": diff.p_value}
        rows[name] = row
    return {"columns": list(COLUMNS), "published_names": PUBLISHED, "rows": rows, "paper": PAPER_ROWS}


def format_table(t: dict[str, Any]) -> str:
    head = f"{'intervention':<34}" + "".join(f"{c:>19}" for c in t["columns"])
    lines = ["LIBERO-Plus, success % (95% Wilson interval; n tasks)", head]
    for mode, row in t["rows"].items():
        p = row.get("parameters") or {}
        shown = mode if "(" in mode else f"{mode} (gamma {p['gamma']:g}, beta {p['beta']:g})"  # a preset's values
        cells = "".join(f"{'':>19}" if c not in row else
                        f"{100 * row[c]['rate']:5.1f} [{100 * row[c]['ci95'][0]:3.0f}-{100 * row[c]['ci95'][1]:3.0f}] "
                        f"n{row[c]['episodes']:<3}" for c in t["columns"])
        lines.append(f"{shown:<34}{cells}")
        for c, d in row.get("paired_to_none", {}).items():
            lines.append(f"  {mode} - none, {c}: {100 * d['difference']:+.1f} points "
                         f"[{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}] on {d['tasks']} tasks, "
                         f"McNemar p={d['mcnemar_p']:.3f}")
    for name, row in t["paper"].items():
        lines.append(f"{name:<34}" + "".join(f"{row[c]:>19.1f}" if c in row else f"{'':>19}" for c in t["columns"]))
    return "\n".join(lines)


def plot(t: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    cols, rows = t["columns"], t["rows"]
    fig, ax = plt.subplots(figsize=(10, 3.8))
    width = 0.8 / max(1, len(rows))
    for i, (mode, row) in enumerate(rows.items()):
        x = np.arange(len(cols)) + i * width
        rate = [100 * row[c]["rate"] if c in row else np.nan for c in cols]
        lo = [100 * (row[c]["rate"] - row[c]["ci95"][0]) if c in row else 0 for c in cols]
        hi = [100 * (row[c]["ci95"][1] - row[c]["rate"]) if c in row else 0 for c in cols]
        ax.bar(x, rate, width, yerr=[lo, hi], capsize=2, label=mode)
    ax.set_xticks(np.arange(len(cols)) + 0.4 - width / 2, [PUBLISHED.get(c, "Total") for c in cols], rotation=15,
                  fontsize=8)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title("LIBERO-Plus by dimension (95% Wilson intervals)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(t: dict[str, Any], out: Path) -> str:
    """table2.json and table2.png into out; returns the printed table."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "table2.json").write_text(json.dumps(t, indent=2) + "\n")
    plot(t, out / "table2.png")
    return format_table(t)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="cofact-client libero --plus output folders")
    p.add_argument("--out", type=Path, default=None,
                   help="where table2.json and table2.png go (default: the first run's folder)")
    args = p.parse_args(argv)
    try:
        t = table(load_records(args.runs))
    except ValueError as exc:
        print(f"libero_plus_report: {exc}", file=sys.stderr)
        return 2
    out = args.out or args.runs[0]
    print(write(t, out))
    print(f"wrote {out / 'table2.json'} and {out / 'table2.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
