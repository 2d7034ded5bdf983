"""Recordings of cofact-make-libero-dataset merged into one, for a training run on all of them:

    python -m cofact_lab.libero_merge --out runs/libero/object01_s90 runs/libero/object01 runs/libero/object_s90

The recordings must share their settings (cofact_libero.json: resolution, noise, seed, ...) and hold different
episodes (no (task, episode) twice); OUT/lerobot is lerobot's merge_datasets of their datasets (of their shards, for a
recording made in processes), with state and
action statistics over all frames as a recording's own, and OUT/attempts.jsonl every attempt of each.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from cofact_lab.libero_dataset import REPO_ID, load_attempts, shard_roots, summary, write_global_stats


def check_recordings(roots: list[Path]) -> list[dict]:
    """The recordings' attempts, after checking they can be merged."""
    if len(roots) < 2:
        raise ValueError("name two recordings or more")
    settings = {}
    for root in roots:
        if not (root / "lerobot" / "meta" / "info.json").is_file() or not (root / "cofact_libero.json").is_file():
            raise ValueError(f"{root}: not a recording of cofact-make-libero-dataset (lerobot/, cofact_libero.json)")
        settings[root] = json.loads((root / "cofact_libero.json").read_text())
    first = roots[0]
    for root in roots[1:]:
        if settings[root] != settings[first]:
            differ = sorted(k for k in settings[first].keys() | settings[root].keys()
                            if settings[first].get(k) != settings[root].get(k))
            raise ValueError(f"{root} was recorded with other settings than {first}: {', '.join(differ)}")
    attempts, seen = [], {}
    for root in roots:
        for a in load_attempts(root / "attempts.jsonl"):
            key = (a["task_id"], a["episode"])
            if key in seen and seen[key] != root:
                raise ValueError(f"task {key[0]} episode {key[1]} is in both {seen[key]} and {root}")
            seen[key] = root
            attempts.append(a)
    return attempts


def source_datasets(root: Path) -> list[Path]:
    """The datasets a recording was built from: its shards' where it was recorded in processes, else its own.
    lerobot 0.6.1's merge offsets a source's meta/episodes file indices although it packs them into one file, so a
    merged dataset cannot be merged again (FileNotFoundError; lerobot #2861); its shards can."""
    if (root / "shards").is_dir():
        shards = [sh / "lerobot" for sh in shard_roots(root) if (sh / "lerobot" / "meta" / "info.json").is_file()]
        if shards:
            return shards
    return [root / "lerobot"]


def merge(out: Path, roots: list[Path]) -> dict:
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    attempts = check_recordings(roots)
    if out.resolve() in {r.resolve() for r in roots}:
        raise ValueError(f"--out {out} is one of the recordings")
    out.mkdir(parents=True, exist_ok=True)
    if (out / "lerobot").exists():
        shutil.rmtree(out / "lerobot")  # rebuilt from the recordings, which stay as they are
    sources = [d for r in roots for d in source_datasets(r)]
    merge_datasets([LeRobotDataset(REPO_ID, root=d) for d in sources], REPO_ID, out / "lerobot")
    write_global_stats(out / "lerobot")
    shutil.copy(roots[0] / "cofact_libero.json", out / "cofact_libero.json")
    (out / "attempts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in attempts))
    return {**summary(out), "recordings": [str(r) for r in roots]}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="the merged recording's directory")
    p.add_argument("recordings", nargs="+", type=Path, help="cofact-make-libero-dataset --out directories")
    args = p.parse_args(argv)
    try:
        out = merge(args.out, args.recordings)
    except ValueError as exc:
        sys.exit(f"libero_merge: {exc}")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
