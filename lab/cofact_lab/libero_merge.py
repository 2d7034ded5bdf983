"""Recordings of cofact-make-libero-dataset merged into one, for a training run on all of them:

    python -m cofact_lab.libero_merge --out runs/libero/object01_s90 runs/libero/object01 runs/libero/object_s90

The recordings must share their settings (cofact_libero.json: resolution, noise, ...) but for the seed, and hold
different episodes (no (seed, task, episode) twice: the same initial state recorded again under another --seed is
another demonstration, its noise and the scene's seeding drawn anew); OUT/lerobot is lerobot's merge_datasets of their
datasets (of their shards, for a recording made in processes), with state and action statistics over all frames as a
recording's own, and OUT/attempts.jsonl every attempt of each, with its recording's seed. --episodes 20-49 keeps only
the episodes of those numbers (here the benchmark's initial states, none of the sampled placements), through lerobot's
delete_episodes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from cofact_lab.libero_dataset import REPO_ID, load_attempts, parse_range, shard_roots, summary, write_global_stats

# another seed, a policy the expert took over from, or pushes off its path: other demonstrations of the same expert
MAY_DIFFER = ("seed", "takeover", "pushes")


def merged_settings(roots: list[Path]) -> dict:
    """The recordings' common settings, after checking they agree on all but MAY_DIFFER; "seed" is the one seed, or
    the sorted list of them where the recordings' differ; "takeover" and "pushes", where any recording has one, are
    each recording's (null for a recording without)."""
    settings = {root: json.loads((root / "cofact_libero.json").read_text()) for root in roots}
    first = roots[0]
    for root in roots[1:]:
        differ = sorted(k for k in settings[first].keys() | settings[root].keys()
                        if k not in MAY_DIFFER and settings[first].get(k) != settings[root].get(k))
        if differ:
            raise ValueError(f"{root} was recorded with other settings than {first}: {', '.join(differ)}")
    seeds = sorted({s for r in roots for s in seeds_of(settings[r])})
    out = {**settings[first], "seed": seeds[0] if len(seeds) == 1 else seeds}
    for key in (k for k in MAY_DIFFER if k != "seed"):  # the seed is merged into one list above
        if any(key in settings[r] for r in roots):
            out[key] = [settings[r].get(key) for r in roots]
    return out


def seeds_of(settings: dict) -> list[int]:
    return settings["seed"] if isinstance(settings["seed"], list) else [settings["seed"]]


def recording_attempts(root: Path) -> list[dict]:
    """ROOT's attempts, each with the seed it was recorded under (a merged recording's carry their own)."""
    seed = json.loads((root / "cofact_libero.json").read_text())["seed"]
    return [{**a, "seed": a.get("seed", seed)} for a in load_attempts(root / "attempts.jsonl")]


def check_recordings(roots: list[Path]) -> tuple[dict, list[dict]]:
    """The recordings' common settings and their attempts, after checking they can be merged."""
    for root in roots:
        if not (root / "lerobot" / "meta" / "info.json").is_file() or not (root / "cofact_libero.json").is_file():
            raise ValueError(f"{root}: not a recording of cofact-make-libero-dataset (lerobot/, cofact_libero.json)")
    settings = merged_settings(roots)
    attempts, seen = [], {}
    for root in roots:
        for a in recording_attempts(root):
            key = (a["seed"], a["task_id"], a["episode"])
            if key in seen and seen[key] != root:
                raise ValueError(f"task {key[1]} episode {key[2]} (seed {key[0]}) is in both {seen[key]} and {root}")
            seen[key] = root
            attempts.append(a)
    return settings, attempts


def source_datasets(root: Path) -> list[Path]:
    """The recordings a recording was built from: its shards where it was recorded in processes, else itself.
    lerobot 0.6.1's merge offsets a source's meta/episodes file indices although it packs them into one file, so a
    merged dataset cannot be merged again (FileNotFoundError; lerobot #2861); its shards can."""
    if (root / "shards").is_dir():
        shards = [sh for sh in shard_roots(root) if (sh / "lerobot" / "meta" / "info.json").is_file()]
        if shards:
            return shards
    return [root]


def episodes_kept(source: Path, keep: set[int] | None, scratch: Path):
    """SOURCE's dataset with only the episodes numbered in KEEP (all where KEEP is None), or None when none is.
    A dataset's episodes are its kept attempts in order; their lengths are checked against the dataset's."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(REPO_ID, root=source / "lerobot")
    if keep is None:
        return dataset
    kept = [a for a in load_attempts(source / "attempts.jsonl") if a["success"]]
    if [a["frames"] for a in kept] != [int(n) for n in dataset.meta.episodes["length"]]:
        raise ValueError(f"{source}: the dataset's episodes are not the kept attempts of attempts.jsonl, so which "
                         "episode is which cannot be told")
    drop = [i for i, a in enumerate(kept) if a["episode"] not in keep]
    if len(drop) == len(kept):
        return None
    if not drop:
        return dataset
    return delete_episodes(dataset, drop, output_dir=scratch, repo_id=REPO_ID)


def merge(out: Path, roots: list[Path], episodes: list[int] | None = None) -> dict:
    from lerobot.datasets.dataset_tools import merge_datasets

    if len(roots) < 2 and episodes is None:
        raise ValueError("name two recordings or more (or one with --episodes)")
    settings, attempts = check_recordings(roots)
    keep = None if episodes is None else set(episodes)
    if keep is not None:
        attempts = [a for a in attempts if a["episode"] in keep]
        if not any(a["success"] for a in attempts):
            raise ValueError(f"no kept episode is numbered {min(keep)} to {max(keep)} as --episodes asks")
    if out.resolve() in {r.resolve() for r in roots}:
        raise ValueError(f"--out {out} is one of the recordings")
    out.mkdir(parents=True, exist_ok=True)
    for stale in (out / "lerobot", out / "kept"):
        if stale.exists():
            shutil.rmtree(stale)  # rebuilt from the recordings, which stay as they are
    sources = [s for r in roots for s in source_datasets(r)]
    datasets = [episodes_kept(s, keep, out / "kept" / str(k)) for k, s in enumerate(sources)]
    merge_datasets([d for d in datasets if d is not None], REPO_ID, out / "lerobot")
    shutil.rmtree(out / "kept", ignore_errors=True)  # the episodes kept were copied into the merge
    write_global_stats(out / "lerobot")
    (out / "cofact_libero.json").write_text(json.dumps(settings, indent=2) + "\n")
    (out / "attempts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in attempts))
    return {**summary(out), "recordings": [str(r) for r in roots]}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="the merged recording's directory")
    p.add_argument("recordings", nargs="+", type=Path, help="cofact-make-libero-dataset --out directories")
    p.add_argument("--episodes", metavar="RANGE",
                   help="keep only the episodes of these numbers (20-49: the benchmark's initial states 20-49)")
    args = p.parse_args(argv)
    try:
        try:
            episodes = None if args.episodes is None else parse_range(args.episodes)
        except ValueError:
            raise ValueError(f"--episodes {args.episodes!r}: episode numbers like 20-49 or 0,3,5") from None
        out = merge(args.out, args.recordings, episodes)
    except ValueError as exc:
        sys.exit(f"libero_merge: {exc}")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
