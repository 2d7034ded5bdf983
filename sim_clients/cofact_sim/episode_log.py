"""A resumable evaluation: one JSON line per finished episode, appended (and flushed) at once;
the summary, its table and its bar chart are derived from the log alone.

Used by every simulated client (LIBERO, reach). The interface:
- `EpisodeLog(out_dir, settings)`: `settings` is a JSON-able dict of what decides the results
  (checkpoint, mode, gamma, beta, step limit, seed, ...). The first run records it in
  `settings.json`; a later run into the same directory with different settings raises
  `SettingsMismatch` (its message names each differing setting), so a resume never mixes runs.
- `log.done(retry_errors=False)`: the episode keys already recorded; with `retry_errors`, episodes
  whose latest record is an error count as not done, so they run again.
- `log.latest(keys)`: one record per episode key (the latest: a retried error is replaced).
- `summarize` / `summary_table` / `write_summary`: success rates as openpi counts them.
Records need "condition", "task_id", "episode", "status" (success | failure | error), "task", "steps"; a line
without them (`{}`, written by hand or by another tool) is skipped like a torn one, so that episode runs again.
"""

from __future__ import annotations

import collections.abc
import json
import os
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

EPISODES_FILE = "episodes.jsonl"
SETTINGS_FILE = "settings.json"


class SettingsMismatch(ValueError):
    """The output directory holds episodes run with other settings; the message names them."""


REQUIRED_FIELDS = ("condition", "task_id", "episode", "status", "task")
STATUSES = ("success", "failure", "error")


def is_record(value: Any) -> bool:
    """Whether a line of the log is a whole episode record (what every reader of the log relies on)."""
    return (isinstance(value, dict) and all(k in value for k in REQUIRED_FIELDS) and value["status"] in STATUSES
            and all(isinstance(value[k], collections.abc.Hashable) for k in ("condition", "task_id", "episode")))


def episode_key(record: dict[str, Any]) -> tuple:
    return (record["condition"], record["task_id"], record["episode"])


class EpisodeLog:
    def __init__(self, out_dir: Path, settings: dict[str, Any] | None = None):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / EPISODES_FILE
        self._repair_tail()
        if settings is not None:
            self._check_settings(json.loads(json.dumps(settings)))  # as they will read back from disk

    def _check_settings(self, settings: dict[str, Any]) -> None:
        path = self.out_dir / SETTINGS_FILE
        if path.exists():
            recorded = json.loads(path.read_text())
            differ = [f"{k}={recorded.get(k)!r} (now {settings.get(k)!r})"
                      for k in sorted(set(recorded) | set(settings))
                      if recorded.get(k) != settings.get(k)]
            if differ:
                raise SettingsMismatch(f"{self.out_dir} holds episodes run with other settings: {', '.join(differ)}; "
                                       f"use another --out, or remove it to start again")
            return
        if self.records():
            raise SettingsMismatch(f"{self.out_dir} holds episodes without recorded settings, so a resume cannot "
                                   f"tell whether they match; use another --out, or remove it to start again")
        path.write_text(json.dumps(settings, indent=2, sort_keys=True))

    def records(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # a line cut short by a crash: that episode runs again
                continue
            if is_record(record):  # valid JSON but not a whole record (`{}`): as a torn line
                out.append(record)
        return out

    def latest(self, keys: Iterable[tuple] | None = None) -> list[dict[str, Any]]:
        """One record per episode (the last written), limited to `keys` when given, in log order."""
        by_key = {episode_key(r): r for r in self.records()}
        wanted = None if keys is None else set(keys)
        return [r for k, r in by_key.items() if wanted is None or k in wanted]

    def done(self, retry_errors: bool = False) -> set[tuple]:
        """Episodes already recorded (errors too, unless retry_errors: then they run again)."""
        return {episode_key(r) for r in self.latest() if not (retry_errors and r["status"] == "error")}

    def _repair_tail(self) -> None:
        """Cut a last line torn by a crash mid-write, so the next record starts on a line of its own (that
        episode runs again)."""
        if not self.path.exists():
            return
        with self.path.open("rb+") as f:
            data = f.read()
            if data and not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)

    def append(self, record: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")  # one write: a crash leaves at most a torn last line
            f.flush()
            os.fsync(f.fileno())


def error_count(records: list[dict[str, Any]]) -> int:
    """Episodes that ended in an error (a failed policy call or environment), not evaluated."""
    return sum(r["status"] == "error" for r in records)


def all_errors(records: list[dict[str, Any]]) -> bool:
    """True when there were episodes and every one of them failed to run (nothing was evaluated)."""
    return bool(records) and all(r["status"] == "error" for r in records)


def summarize(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Per condition (unperturbed, a perturbation or a LIBERO-Pro family) and task, as openpi counts
    LIBERO success: every episode is in the denominator, an error counts as a failure (and is listed
    apart too), and a condition's rate is its total successes over its total episodes."""
    from cofact_client.paired_stats import wilson

    table: dict[str, dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in records:
        row = table[r["condition"]].setdefault(r["task_id"], {"task": r["task"], "episodes": 0, "successes": 0,
                                                               "errors": 0, "steps": 0})
        row["episodes"] += 1
        row["successes"] += int(r["status"] == "success")
        row["errors"] += int(r["status"] == "error")
        row["steps"] += r.get("steps", 0)
    summary: dict[str, Any] = {"conditions": {}}
    for condition, tasks in sorted(table.items()):
        for row in tasks.values():
            row["success_rate"] = row["successes"] / row["episodes"]
        episodes = sum(r["episodes"] for r in tasks.values())
        successes = sum(r["successes"] for r in tasks.values())
        summary["conditions"][condition] = {
            "tasks": {str(k): v for k, v in sorted(tasks.items())},
            "success_rate": successes / episodes,
            "success_ci95": list(wilson(successes, episodes)),
            "successes": successes,
            "episodes": episodes,
            "errors": sum(r["errors"] for r in tasks.values()),
        }
        if condition_caption(condition) != condition:
            summary["conditions"][condition]["note"] = APPROXIMATION
    return summary


APPROXIMATION = "the project's approximation, not LIBERO-Plus"


def condition_caption(condition: str) -> str:
    """A condition's name as outputs show it: --perturb's categories are labelled approximations, so that no
    result is read as LIBERO-Plus's (whose conditions are plus:<dimension>)."""
    from cofact_sim.perturbations import CATEGORIES

    return f"{condition} ({APPROXIMATION})" if condition.split(":")[0] in CATEGORIES else condition


def summary_table(summary: dict[str, Any]) -> str:
    lines = []
    for condition, c in summary["conditions"].items():
        lines.append(f"condition: {condition_caption(condition)}")
        lines.append(f"  {'task':<4} {'success':>8} {'episodes':>8} {'errors':>6}  instruction")
        for tid, row in c["tasks"].items():
            lines.append(f"  {tid:<4} {100 * row['success_rate']:>7.1f}% {row['episodes']:>8} {row['errors']:>6}  "
                         f"{row['task']}")
        lo, hi = c["success_ci95"]
        lines.append(f"  {'all':<4} {100 * c['success_rate']:>7.1f}% {c['episodes']:>8} {c['errors']:>6}  "
                     f"({c['successes']}/{c['episodes']}, 95% CI {100 * lo:.1f}-{100 * hi:.1f}%; errors count as "
                     f"failures)")
    return "\n".join(lines)


def applied_parameters(records: Iterable[dict[str, Any]]) -> str:
    """The CofactVLA parameters the server applied in these episodes, with the intervention they are, e.g.
    "opg+ccr: mode opg, gamma 2, beta 0.15"."""
    from cofact_client.vocabulary import intervention_label

    # an episode that errored before any reply holds the requested mode, but no applied gamma or beta
    seen = sorted({(r.get("mode"), r.get("gamma"), r.get("beta")) for r in records
                   if None not in (r.get("mode"), r.get("gamma"), r.get("beta"))}, key=str)
    return "; ".join(f"{intervention_label(m, g, b)}: mode {m}, gamma {g:g}, beta {b:g}"
                     for m, g, b in seen) or "parameters unknown"


def write_summary(out_dir: Path, records: list[dict[str, Any]], title: str,
                  checkpoint: str | None = None) -> dict[str, Any]:
    """summary.json and success_per_task.png; the plot's title names the applied parameters and the checkpoint."""
    summary = summarize(records)
    summary["title"] = title
    summary["parameters"] = applied_parameters(records)
    summary["checkpoint"] = checkpoint
    (Path(out_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_summary(summary, Path(out_dir) / "success_per_task.png", title)
    return summary


def plot_summary(summary: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib.pyplot as plt

    fig = summary_figure(summary, title)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary_figure(summary: dict[str, Any], title: str):
    """Bars per task and condition, each labelled with its successes/episodes; the legend carries each
    condition's overall rate and 95% interval, so a 0% run still reads as measured."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = list(summary["conditions"])
    task_ids = sorted({int(t) for c in summary["conditions"].values() for t in c["tasks"]})
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(task_ids) * max(1, len(conditions)) + 2), 4.2))
    width = 0.8 / max(1, len(conditions))
    for j, cond in enumerate(conditions):
        c = summary["conditions"][cond]
        xs = [t + (j - (len(conditions) - 1) / 2) * width for t in range(len(task_ids))]
        rows = [c["tasks"].get(str(t)) for t in task_ids]
        lo, hi = c["success_ci95"]
        bars = ax.bar(xs, [100 * r["success_rate"] if r else 0.0 for r in rows], width,
                      label=f"{condition_caption(cond)}: {100 * c['success_rate']:.1f}% "
                            f"({c['successes']}/{c['episodes']}, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)")
        for bar, r in zip(bars, rows):
            if r:
                ax.annotate(f"{r['successes']}/{r['episodes']}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            ha="center", va="bottom", fontsize=7, xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(range(len(task_ids)), [str(t) for t in task_ids])
    ax.set_xlabel("task")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 110)
    checkpoint = Path(summary["checkpoint"]).name if summary.get("checkpoint") else "checkpoint unknown"
    ax.set_title(f"{title}\n{summary.get('parameters', '')} · {checkpoint}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig
