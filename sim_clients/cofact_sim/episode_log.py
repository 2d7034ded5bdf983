"""A resumable evaluation: one JSON line per finished episode, appended (and flushed) at once;
the summary, its table and its bar chart are derived from the log alone."""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable

EPISODES_FILE = "episodes.jsonl"


def episode_key(record: dict[str, Any]) -> tuple:
    return (record["condition"], record["task_id"], record["episode"])


class EpisodeLog:
    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / EPISODES_FILE

    def records(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a line cut short by a crash: that episode runs again
                continue
        return out

    def done(self) -> set[tuple]:
        """Episodes already recorded (errors too, so a rerun does not repeat them)."""
        return {episode_key(r) for r in self.records()}

    def append(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Per condition (unperturbed or a perturbation) and task: success rate over episodes that ran
    (errors are counted apart, neither success nor failure)."""
    table: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in records:
        row = table[r["condition"]].setdefault(r["task_id"], {"task": r["task"], "episodes": 0, "successes": 0,
                                                               "errors": 0, "steps": 0})
        if r["status"] == "error":
            row["errors"] += 1
            continue
        row["episodes"] += 1
        row["successes"] += int(r["status"] == "success")
        row["steps"] += r["steps"]
    summary: dict[str, Any] = {"conditions": {}}
    for condition, tasks in sorted(table.items()):
        for row in tasks.values():
            row["success_rate"] = row["successes"] / row["episodes"] if row["episodes"] else None
        rates = [row["success_rate"] for row in tasks.values() if row["success_rate"] is not None]
        summary["conditions"][condition] = {
            "tasks": {str(k): v for k, v in sorted(tasks.items())},
            "average_success_rate": sum(rates) / len(rates) if rates else None,
            "episodes": sum(r["episodes"] for r in tasks.values()),
            "errors": sum(r["errors"] for r in tasks.values()),
        }
    return summary


def summary_table(summary: dict[str, Any]) -> str:
    lines = []
    for condition, c in summary["conditions"].items():
        lines.append(f"condition: {condition}")
        lines.append(f"  {'task':<4} {'success':>8} {'episodes':>8} {'errors':>6}  instruction")
        for tid, row in c["tasks"].items():
            rate = "-" if row["success_rate"] is None else f"{100 * row['success_rate']:.1f}%"
            lines.append(f"  {tid:<4} {rate:>8} {row['episodes']:>8} {row['errors']:>6}  {row['task']}")
        avg = "-" if c["average_success_rate"] is None else f"{100 * c['average_success_rate']:.1f}%"
        lines.append(f"  {'avg':<4} {avg:>8} {c['episodes']:>8} {c['errors']:>6}")
    return "\n".join(lines)


def write_summary(out_dir: Path, records: list[dict[str, Any]], title: str) -> dict[str, Any]:
    summary = summarize(records)
    summary["title"] = title
    (Path(out_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_summary(summary, Path(out_dir) / "success_per_task.png", title)
    return summary


def plot_summary(summary: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = list(summary["conditions"])
    task_ids = sorted({int(t) for c in summary["conditions"].values() for t in c["tasks"]})
    fig, ax = plt.subplots(figsize=(max(5, 0.7 * len(task_ids) * max(1, len(conditions)) + 2), 3.6))
    width = 0.8 / max(1, len(conditions))
    for j, cond in enumerate(conditions):
        tasks = summary["conditions"][cond]["tasks"]
        ys = [100 * (tasks.get(str(t), {}).get("success_rate") or 0.0) for t in task_ids]
        ax.bar([t + (j - (len(conditions) - 1) / 2) * width for t in range(len(task_ids))], ys, width, label=cond)
    ax.set_xticks(range(len(task_ids)), [str(t) for t in task_ids])
    ax.set_xlabel("task")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    if len(conditions) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
