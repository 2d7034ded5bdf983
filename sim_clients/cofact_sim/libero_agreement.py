"""Do several policies win the same LIBERO episodes? Runs of the same episodes (task, initial state, seed) by
several checkpoints or interventions, as a grid of who won which episode, and the test of whether some episodes
are easier than others beyond chance: the number of rows that win each episode, against what rows with their own
success rates but no shared easy episodes would give (each row's outcomes shuffled across the episodes of each
task, the variance of the per-episode count as the statistic; one-sided permutation p). Low agreement says the
outcome of an episode is decided more by the policy's own noise in closed loop than by the placement. Writes
agreement.json and agreement.png, and prints a summary:

    python -m cofact_sim.libero_agreement plain/none recipe/none longer/none --out out/agreement
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cofact_sim.libero_paired_report import load_records


def outcome_grid(records: list[dict[str, Any]], condition: str) -> tuple[list[str], list[tuple[int, int]], np.ndarray]:
    """The rows (in the order the runs were given), the (task, episode)s every row ran, and a rows x episodes
    array of successes."""
    by_row: dict[str, dict[tuple[int, int], bool]] = {}
    for r in records:
        if r["condition"] == condition:
            by_row.setdefault(r["row"], {})[(r["task_id"], r["episode"])] = bool(r["success"])
    if len(by_row) < 2:
        raise ValueError(f"condition {condition!r} has {len(by_row)} row(s); agreement needs runs of at least two")
    episodes = sorted(set.intersection(*(set(v) for v in by_row.values())))
    if not episodes:
        raise ValueError(f"the rows of condition {condition!r} share no episode")
    rows = list(by_row)
    return rows, episodes, np.array([[by_row[r][e] for e in episodes] for r in rows], dtype=bool)


def agreement(wins: np.ndarray, tasks: np.ndarray, permutations: int = 10000, seed: int = 0) -> dict[str, Any]:
    """The per-episode win count's variance and histogram, observed and under shuffling each row's outcomes
    within each task (which keeps every row's success count per task)."""
    rng = np.random.default_rng(seed)
    n_rows = wins.shape[0]

    def histogram(counts: np.ndarray) -> np.ndarray:
        return np.bincount(counts, minlength=n_rows + 1)

    observed = wins.sum(axis=0)
    null_var, null_hist = np.empty(permutations), np.zeros(n_rows + 1)
    shuffled = wins.copy()
    task_columns = [np.flatnonzero(tasks == task) for task in np.unique(tasks)]
    for i in range(permutations):
        for cols in task_columns:
            for row in range(n_rows):
                shuffled[row, cols] = wins[row, rng.permutation(cols)]
        counts = shuffled.sum(axis=0)
        null_var[i] = counts.var()
        null_hist += histogram(counts)
    return {"episodes": int(wins.shape[1]), "rows": n_rows,
            "variance_of_wins_per_episode": float(observed.var()),
            "variance_if_no_episode_is_easier": float(null_var.mean()),
            "p_value": float((1 + (null_var >= observed.var() - 1e-12).sum()) / (1 + permutations)),
            "permutations": permutations,
            "episodes_won_by_k_rows": histogram(observed).tolist(),
            "expected_if_no_episode_is_easier": (null_hist / permutations).round(3).tolist()}


def plot(rows: list[str], episodes: list[tuple[int, int]], wins: np.ndarray, result: dict[str, Any],
         path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (grid, hist) = plt.subplots(1, 2, figsize=(11, 0.5 * len(rows) + 2.2), width_ratios=(3, 1))
    grid.imshow(wins, cmap="Greens", vmin=0, vmax=1.3, aspect="auto", interpolation="nearest")
    grid.set_yticks(range(len(rows)), rows, fontsize=7)
    grid.set_xticks(range(len(episodes)), [f"{t}:{e}" for t, e in episodes], fontsize=5, rotation=90)
    grid.set_xlabel("task:initial state (dark: success)", fontsize=8)
    grid.set_title("which episodes each row won", fontsize=9)
    k = np.arange(len(rows) + 1)
    hist.bar(k - 0.2, result["episodes_won_by_k_rows"], 0.4, label="observed")
    hist.bar(k + 0.2, result["expected_if_no_episode_is_easier"], 0.4, label="no easier episodes")
    hist.set(xlabel="rows winning the episode", ylabel="episodes", xticks=k)
    hist.set_title(f"permutation p = {result['p_value']:.3g}", fontsize=9)
    hist.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="cofact-client libero output folders of the same episodes")
    p.add_argument("--condition", default="none", help="the condition compared (default: the suite's own scenes)")
    p.add_argument("--permutations", type=int, default=10000)
    p.add_argument("--out", type=Path, required=True, help="where agreement.json and agreement.png go")
    args = p.parse_args(argv)
    try:
        rows, episodes, wins = outcome_grid(load_records(args.runs), args.condition)
    except ValueError as exc:
        print(f"libero_agreement: {exc}", file=sys.stderr)
        return 2
    result = agreement(wins, np.array([t for t, _ in episodes]), args.permutations)
    result["grid"] = {row: [e for e, won in zip(episodes, line) if won] for row, line in zip(rows, wins.tolist())}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "agreement.json").write_text(json.dumps(result, indent=1) + "\n")
    plot(rows, episodes, wins, result, args.out / "agreement.png")
    for row, line in zip(rows, wins):
        print(f"{row}: {int(line.sum())}/{len(episodes)}")
    print(f"episodes won by k of {len(rows)} rows (k = 0, 1, ...): {result['episodes_won_by_k_rows']}; if no "
          f"episode were easier: {result['expected_if_no_episode_is_easier']}; permutation p = {result['p_value']:.3g}")
    print(f"wrote {args.out / 'agreement.json'} and {args.out / 'agreement.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
