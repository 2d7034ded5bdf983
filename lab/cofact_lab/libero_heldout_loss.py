"""The flow-matching loss of LIBERO saves on a recording: on episodes a save was trained on against episodes it never
saw (a held-out recording of new placements), with the same noise and flow times for every save, so the saves pair
frame by frame and a fit tells itself from the data's spread.

    python -m cofact_lab.libero_heldout_loss --dataset train=runs/libero/object01/lerobot \\
        --dataset heldout=runs/libero/object_s90/lerobot --ckpt bundled=libero-object \\
        --ckpt ord_s1=runs/libero/train_ord_s1/train/checkpoints/004000/pretrained_model --frames 2000 --out DIR

Each save is loaded as cofact-serve loads it (its own processor and statistics) and asked for lerobot's pi0.5 loss
in eval mode (plain pi0.5: no CCR, no dropout, whatever the save was trained with), on FRAMES frames spread evenly
over each recording, DRAWS noise and time draws a frame. DIR/heldout_loss.json holds the means with their standard
errors over frames, per task and the saves' paired differences on the same frames; heldout_loss.png the means.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def named(text: str, what: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise ValueError(f"{what} {text!r}: expected NAME=PATH")
    return name, value


def frame_indices(n_frames: int, wanted: int) -> list[int]:
    """WANTED frame indices spread evenly over the recording (all of them when it holds fewer)."""
    if wanted >= n_frames:
        return list(range(n_frames))
    return sorted({int(i) for i in np.linspace(0, n_frames - 1, wanted).round()})


def open_recording(root: Path, config):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    from cofact_lab.libero_dataset import REPO_ID

    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=resolve_delta_timestamps(config, meta))


def per_frame_losses(loaded, dataset, indices: list[int], draws: int, batch_size: int, seed: int) -> np.ndarray:
    """(len(indices), draws) losses; batch b, draw d is seeded by (seed, b, d), so saves of the same shapes see the
    same noise and flow times on the same frames."""
    import torch
    from torch.utils.data import DataLoader, Subset

    loader = DataLoader(Subset(dataset, indices), batch_size=batch_size, shuffle=False, num_workers=0)
    out = []
    with torch.no_grad():
        for b, raw in enumerate(loader):
            batch = loaded.preprocessor(raw)
            cols = []
            for d in range(draws):
                torch.manual_seed(seed * 1_000_003 + b * 101 + d)
                per_sample, _ = loaded.policy.forward(batch, reduction="none")
                cols.append(per_sample.float().cpu().numpy())
            out.append(np.stack(cols, axis=1))
    return np.concatenate(out)


def summarise(losses: np.ndarray) -> dict:
    per_frame = losses.mean(axis=1)
    return {"mean": float(per_frame.mean()), "se": float(per_frame.std(ddof=1) / np.sqrt(len(per_frame))),
            "frames": len(per_frame)}


def plot(result: dict, path: Path) -> None:
    """Each save's mean loss on each recording, with two standard errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    saves, recordings = list(result["ckpts"]), list(result["datasets"])
    width = 0.8 / len(recordings)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(saves), 3.4))
    for k, d in enumerate(recordings):
        means = [result["loss"][c][d]["mean"] for c in saves]
        errs = [2 * result["loss"][c][d]["se"] for c in saves]
        ax.bar(np.arange(len(saves)) + (k - (len(recordings) - 1) / 2) * width, means, width, yerr=errs, capsize=3,
               label=d)
    ax.set_xticks(np.arange(len(saves)), saves, rotation=20, ha="right")
    ax.set_ylabel("flow-matching loss (mean, 2 s.e.)")
    ax.set_title(f"{result['frames']} frames a recording, {result['draws']} draws a frame", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", action="append", required=True, metavar="NAME=DIR",
                   help="a LeRobotDataset root of cofact-make-libero-dataset (its lerobot/ folder); repeatable")
    p.add_argument("--ckpt", action="append", required=True, metavar="NAME=CKPT",
                   help="a save cofact-serve --ckpt takes (a folder or a bundled name); repeatable")
    p.add_argument("--frames", type=int, default=2000, help="frames a recording, spread evenly over it")
    p.add_argument("--draws", type=int, default=4, help="noise and flow-time draws a frame")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args(argv)
    try:
        datasets = dict(named(d, "--dataset") for d in args.dataset)
        ckpts = dict(named(c, "--ckpt") for c in args.ckpt)
        for name, root in datasets.items():
            if not (Path(root) / "meta" / "info.json").is_file():
                raise ValueError(f"--dataset {name}={root}: no LeRobotDataset there (meta/info.json missing)")
        if args.frames < 2 or args.draws < 1:
            raise ValueError("--frames must be 2 or more and --draws 1 or more")
    except ValueError as exc:
        sys.exit(f"libero_heldout_loss: {exc}")

    import torch

    from cofact_server.model.checkpoints.loading import CheckpointError, load_policy

    torch.set_num_threads(args.threads)
    losses: dict[str, dict[str, np.ndarray]] = {}
    tasks: dict[str, np.ndarray] = {}
    opened: dict[tuple, object] = {}  # a recording is opened once for every save of the same chunk
    result: dict = {"frames": args.frames, "draws": args.draws, "seed": args.seed, "threads": args.threads,
                    "datasets": datasets, "ckpts": ckpts, "loss": {}, "paired": {}}
    for cname, ckpt in ckpts.items():
        t0 = time.perf_counter()
        try:
            loaded = load_policy(ckpt, device="cpu", dtype="float32")
        except (CheckpointError, FileNotFoundError, ValueError) as exc:
            sys.exit(f"libero_heldout_loss: --ckpt {cname}={ckpt}: {exc}")
        losses[cname] = {}
        for dname, root in datasets.items():
            key = (dname, tuple(loaded.policy.config.action_delta_indices))
            if key not in opened:
                opened[key] = open_recording(Path(root), loaded.policy.config)
            dataset = opened[key]
            indices = frame_indices(len(dataset), args.frames)
            if dname not in tasks:
                tasks[dname] = np.asarray(dataset.hf_dataset.select(indices)["task_index"]).reshape(-1)
            losses[cname][dname] = per_frame_losses(loaded, dataset, indices, args.draws, args.batch_size, args.seed)
            s = summarise(losses[cname][dname])
            s["per_task"] = {str(int(t)): summarise(losses[cname][dname][tasks[dname] == t])
                             for t in np.unique(tasks[dname])}
            result["loss"].setdefault(cname, {})[dname] = s
            print(f"{cname:>16} on {dname:<10} {s['mean']:.4f} +- {s['se']:.4f} ({s['frames']} frames)", flush=True)
        result["loss"][cname]["seconds"] = round(time.perf_counter() - t0, 1)
    names = list(ckpts)
    for a in names:
        for b in names[names.index(a) + 1:]:
            for dname in datasets:
                diff = (losses[b][dname] - losses[a][dname]).mean(axis=1)
                result["paired"][f"{b} - {a} on {dname}"] = {
                    "mean": float(diff.mean()), "se": float(diff.std(ddof=1) / np.sqrt(len(diff)))}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "heldout_loss.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(result, args.out / "heldout_loss.png")
    for key, d in result["paired"].items():
        print(f"paired {key}: {d['mean']:+.4f} +- {d['se']:.4f}")


if __name__ == "__main__":
    main()
