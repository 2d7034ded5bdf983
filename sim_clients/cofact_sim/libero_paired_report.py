"""LIBERO runs side by side: per condition (the suite itself, a LIBERO-Pro family such as `pro:task`, a --perturb
category) and task, each intervention's success rate with its 95% Wilson interval, and each intervention but none
paired against none on the episodes both ran (the same task, initial state and seed: bootstrap interval,
McNemar's exact p), and how smooth the executed actions were (the mean over episodes of each episode's mean seam
between chunks and mean jerk, as the client records them). The rows are the parameters the server applied (as in
libero_plus_report). Runs of more than one checkpoint (the server's, from each run.json) get a row per checkpoint
and intervention, each paired against none of its own checkpoint and against the same intervention of the first
checkpoint given; so do runs of one checkpoint whose client executed the chunks another way (EXECUTION: replan
steps, simulated delay, RTC, step limit) or whose server sampled them with another noise scale (SAMPLING). Reads
any number of `cofact-client libero` output folders, writes paired.json and paired.png, and prints a markdown table:

    python -m cofact_sim.libero_paired_report out/none out/opg out/cfg --out out/report
    python -m cofact_sim.libero_paired_report plain/none recipe/none recipe/opg --out out/recipe
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from cofact_client.paired_stats import paired_difference, wilson
from cofact_client.vocabulary import PARAMETERS
from cofact_sim.libero_plus_report import row_of, run_settings, with_rows

ALL_TASKS = "all"
# the client's settings that change the closed loop without being an intervention (cofact_sim.evaluation.run_settings)
EXECUTION = ("replan_steps", "simulated_delay_steps", "rtc", "rtc_horizon", "max_steps")
# the server's settings that change the chunks it samples (from run.json's server metadata; absent: pi0.5's own)
SAMPLING = {"noise_scale": 1.0}
SMOOTHNESS = ("seam_mean", "jerk_mean")  # per-episode means the client records (cofact_client.runtime.smoothness)


def served_by(run: Path) -> dict[str, Any]:
    """The server metadata the run's client recorded (run.json's "server"; {} without run.json)."""
    info = run / "run.json"
    return json.loads(info.read_text()).get("server", {}) if info.is_file() else {}


def policy_name(run: Path) -> str | None:
    """The checkpoint the run's server served, by a short name: a bundled one's directory name, a lerobot-train
    save's run directory and step (RUN/train/checkpoints/STEP/pretrained_model: `RUN@STEP`); None without run.json."""
    checkpoint = served_by(run).get("checkpoint")
    if not checkpoint:
        return None
    path = Path(checkpoint)
    if path.name == "pretrained_model" and len(path.parents) > 3 and path.parents[1].name == "checkpoints":
        return f"{path.parents[3].name}@{path.parent.name}"
    return path.name


def execution(run: Path) -> dict[str, Any]:
    """How the run's client executed the chunks (settings.json's EXECUTION keys that it holds) and how its server
    sampled them (SAMPLING, from run.json)."""
    settings, server = run_settings(run), served_by(run)
    return {**{k: settings[k] for k in EXECUTION if k in settings},
            **{k: server.get(k, default) for k, default in SAMPLING.items()}}


def load_records(runs: list[Path]) -> list[dict[str, Any]]:
    """The episodes of the runs (LIBERO-Plus's excepted: libero_plus_report reads those), each with its `row`
    (`POLICY: intervention` when the runs served more than one checkpoint, or executed its chunks in more than one
    way: then POLICY names that too, e.g. `libero-object (replan_steps 2)`), `intervention` and `policy`; the last
    record of each (row, condition, task, episode) across the runs is kept."""
    executions = {run: execution(run) for run in runs}
    differing = [k for k in (*EXECUTION, *SAMPLING) if len({json.dumps(e.get(k)) for e in executions.values()}) > 1]
    loaded = []
    for run in runs:
        log = run / "episodes.jsonl"
        if not log.is_file():
            raise ValueError(f"{run}: no episodes.jsonl (not a cofact-client libero output folder)")
        records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        policy = policy_name(run)
        if differing:  # the same checkpoint run another way is another closed-loop policy
            how = ", ".join(f"{k} {executions[run].get(k)}" for k in differing)
            policy = f"{policy or 'unknown checkpoint'} ({how})"
        loaded += [{**r, "intervention": r["row"], "policy": policy}
                   for r in with_rows([r for r in records if not r.get("plus") and "task_id" in r], run)]
    several = len({r["policy"] for r in loaded}) > 1
    latest: dict[tuple, dict] = {}
    for r in loaded:
        if several:
            r["row"] = f"{r['policy'] or 'unknown checkpoint'}: {r['intervention']}"
        latest[(r["row"], r["condition"], r["task_id"], r["episode"])] = r
    if not latest:
        raise ValueError(f"no LIBERO episodes in {', '.join(map(str, runs))}")
    return list(latest.values())


def _rate(outcomes: list[bool]) -> dict[str, Any]:
    k, n = sum(outcomes), len(outcomes)
    return {"rate": k / n, "successes": k, "episodes": n, "ci95": list(wilson(k, n))}


def _paired(a: dict[tuple[int, int], bool], b: dict[tuple[int, int], bool], tasks: list) -> dict[str, Any]:
    """b against a on the (task, episode)s both ran, per task and over all."""
    out = {}
    for task in [*tasks, ALL_TASKS]:
        both = sorted(k for k in set(a) & set(b) if task in (ALL_TASKS, k[0]))
        if both:
            d = paired_difference({i: a[k] for i, k in enumerate(both)}, {i: b[k] for i, k in enumerate(both)})
            out[str(task)] = {"difference": d.difference, "ci95": list(d.ci95), "episodes": d.episodes,
                              "mcnemar_p": d.p_value}
    return out


def table(records: list[dict[str, Any]]) -> dict[str, Any]:
    """{condition: {row: {task or "all": rate, "paired_to_none": {task or "all": difference}}}}; with more than one
    checkpoint, rows of the later ones also carry "paired_to_policy" (the same intervention of the first one)."""
    first_policy = records[0].get("policy") if records else None
    key_of = {}  # row -> (policy, intervention)
    outcomes: dict[str, dict[str, dict[tuple[int, int], bool]]] = {}
    scene_done: dict[tuple[str, str], list[bool]] = {}  # the override split: episodes that did the scene's own task
    smoothness: dict[tuple[str, str], dict[str, list[float]]] = {}
    params: dict[str, dict[str, Any]] = {}
    for r in records:
        name = row_of(r)
        key_of[name] = (r.get("policy"), r.get("intervention", name))
        outcomes.setdefault(r["condition"], {}).setdefault(name, {})[(r["task_id"], r["episode"])] = bool(r["success"])
        params[name] = {k: r.get(k) for k in PARAMETERS}
        if "scene_task_done" in r:
            scene_done.setdefault((r["condition"], name), []).append(bool(r["scene_task_done"]))
        for key in SMOOTHNESS:
            if r.get(key) is not None:
                smoothness.setdefault((r["condition"], name), {}).setdefault(key, []).append(float(r[key]))
    order = {p: i for i, p in enumerate(dict.fromkeys(r.get("policy") for r in records))}
    conditions: dict[str, Any] = {}
    for condition, rows in sorted(outcomes.items()):
        tasks = sorted({t for by_episode in rows.values() for t, _ in by_episode})
        out: dict[str, Any] = {}
        for name, by_episode in sorted(rows.items(), key=lambda kv: (order[key_of[kv[0]][0]],
                                                                     key_of[kv[0]][1] != "none", kv[0])):
            row: dict[str, Any] = {"parameters": params[name], "tasks": {},
                                   # each episode's outcome, [task, episode, success]: a later run pairs against
                                   # this row from the report alone, without the run's folder
                                   "outcomes": [[t, e, int(s)] for (t, e), s in sorted(by_episode.items())]}
            if (condition, name) in scene_done:
                row["scene_task_done"] = _rate(scene_done[(condition, name)])
            if (condition, name) in smoothness:
                row["smoothness"] = {key: {"mean": sum(v) / len(v), "episodes": len(v)}
                                     for key, v in smoothness[(condition, name)].items()}
            for task in [*tasks, ALL_TASKS]:
                seen = [s for (t, _), s in by_episode.items() if task in (ALL_TASKS, t)]
                if seen:
                    row["tasks"][str(task)] = _rate(seen)
            policy, intervention = key_of[name]
            none = next((n for n in rows if key_of[n] == (policy, "none")), None)
            if intervention != "none" and none is not None:
                row["paired_to_none"] = _paired(rows[none], by_episode, tasks)
            same = next((n for n in rows if key_of[n] == (first_policy, intervention)), None)
            if policy != first_policy and same is not None:
                row["paired_to_policy"] = {"against": first_policy, "tasks": _paired(rows[same], by_episode, tasks)}
            out[name] = row
        conditions[condition] = {"tasks": [str(t) for t in tasks], "rows": out}
    return {"conditions": conditions}


def _cell(rate: dict[str, Any]) -> str:
    return (f"{rate['successes']}/{rate['episodes']} ({100 * rate['rate']:.0f}%, "
            f"[{100 * rate['ci95'][0]:.0f}, {100 * rate['ci95'][1]:.0f}])")


def _points(d: dict[str, Any] | None) -> str:
    return (f"{100 * d['difference']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], "
            f"p={d['mcnemar_p']:.3g} ({d['episodes']} pairs)") if d else ""


def format_table(t: dict[str, Any]) -> str:
    lines = []
    for condition, c in t["conditions"].items():
        cols = [*c["tasks"], ALL_TASKS]
        scene = any("scene_task_done" in row for row in c["rows"].values())
        smooth = any("smoothness" in row for row in c["rows"].values())
        against = next((row["paired_to_policy"]["against"] for row in c["rows"].values() if "paired_to_policy" in row),
                       None)
        lines += [f"condition {condition}: success (95% Wilson); paired: points [bootstrap 95%], McNemar p",
                  "| intervention | " + " | ".join(f"task {x}" if x != ALL_TASKS else "all" for x in cols)
                  + " | paired to none (all) |" + (f" paired to {against} (all) |" if against else "")
                  + (" the scene's own task done instead |" if scene else "")
                  + (" seam (mean) | jerk (mean) |" if smooth else ""),
                  "|---" * (len(cols) + 2 + bool(against) + scene + 2 * smooth) + "|"]
        for name, row in c["rows"].items():
            cells = [_cell(row["tasks"][x]) if x in row["tasks"] else "" for x in cols]
            paired = _points(row.get("paired_to_none", {}).get(ALL_TASKS))
            policy = f" {_points(row.get('paired_to_policy', {}).get('tasks', {}).get(ALL_TASKS))} |" if against else ""
            done = (f" {_cell(row['scene_task_done'])} |" if "scene_task_done" in row else " |") if scene else ""
            means = row.get("smoothness", {})
            motion = "".join(f" {means[k]['mean']:.3f} |" if k in means else " |" for k in SMOOTHNESS) if smooth else ""
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {paired} |" + policy + done + motion)
        lines.append("")
    return "\n".join(lines)


def plot(t: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    conditions = list(t["conditions"])
    names = list(dict.fromkeys(n for c in t["conditions"].values() for n in c["rows"]))  # the table's row order
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(conditions), 3.6))
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        cells = [t["conditions"][c]["rows"].get(name, {}).get("tasks", {}).get(ALL_TASKS) for c in conditions]
        rate = [100 * x["rate"] if x else np.nan for x in cells]
        lo = [100 * (x["rate"] - x["ci95"][0]) if x else 0 for x in cells]
        hi = [100 * (x["ci95"][1] - x["rate"]) if x else 0 for x in cells]
        ax.bar(np.arange(len(conditions)) + i * width, rate, width, yerr=[lo, hi], capsize=2, label=name)
    ax.set_xticks(np.arange(len(conditions)) + 0.4 - width / 2, conditions, fontsize=8)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title("LIBERO success by condition (95% Wilson intervals)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="cofact-client libero output folders")
    p.add_argument("--out", type=Path, default=None,
                   help="where paired.json and paired.png go (default: the first run)")
    args = p.parse_args(argv)
    try:
        t = table(load_records(args.runs))
    except ValueError as exc:
        print(f"libero_paired_report: {exc}", file=sys.stderr)
        return 2
    out = args.out or args.runs[0]
    out.mkdir(parents=True, exist_ok=True)
    (out / "paired.json").write_text(json.dumps(t, indent=2) + "\n")
    plot(t, out / "paired.png")
    print(format_table(t))
    print(f"wrote {out / 'paired.json'} and {out / 'paired.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
