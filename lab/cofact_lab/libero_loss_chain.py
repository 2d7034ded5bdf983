"""The loss of a chain of LIBERO training runs, each started from the last one's save (`cofact-train-libero
--init-from`), on one step axis: a plot with each stage its own colour and the stages' curves as portable JSON.
With --side-by-side, runs trained apart (a plain run and the CofactVLA recipe's) each from step 0 instead. A run is
its directory (RUN/loss.json) or a curve this tool wrote (loss_NAME.json), so a run whose directory is gone can be
drawn beside a new one.

    python -m cofact_lab.libero_loss_chain runs/libero/train_plain runs/libero/train_ft60 runs/libero/train_ft88 \\
        --names plain ft60 ft88 --out docs/libero_object
    python -m cofact_lab.libero_loss_chain docs/libero_object/bundled/loss_libero-object.json \\
        runs/libero/train_cofact --names plain recipe --side-by-side --out docs/libero_object/recipe
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path


def start_step(settings: dict) -> int | None:
    """The step of the save a run started from (`--init-from RUN/train/checkpoints/STEP/pretrained_model`)."""
    m = re.search(r"checkpoints/(\d+)/pretrained_model", str(settings.get("init_from") or ""))
    return int(m.group(1)) if m else None


def loss_file(run: Path) -> Path:
    """RUN/loss.json of a run directory, or the curve file itself."""
    return run if run.is_file() else run / "loss.json"


def chain(runs: list[Path], side_by_side: bool = False) -> list[dict]:
    """Each run's curve (from RUN/loss.json) shifted to where the save it started from stands in the chain (the
    steps logged after that save, by a run stopped later, are left out), with its settings; side by side, each
    from step 0 as logged."""
    stages, offset = [], 0
    for run in runs:
        record = json.loads(loss_file(run).read_text())
        if not record["curve"]:
            raise ValueError(f"{run}: its loss.json holds no logged step")
        raw = record.get("settings", {})
        start = raw.get("init_from_step", start_step(raw))  # a curve file this tool wrote holds the step itself
        if stages and not side_by_side:
            if start is not None:  # the last stage counts up to the save this one started from
                stages[-1]["curve"] = [c for c in stages[-1]["curve"] if c[0] <= start]
                offset = stages[-1]["step_offset_in_chain"] + start
            else:
                offset = stages[-1]["step_offset_in_chain"] + stages[-1]["curve"][-1][0]
        keep = ("steps", "batch_size", "lr", "threads", "cofact", "augment", "seed") + (() if start else ("patch",))
        settings = {k: raw[k] for k in keep if k in raw} | ({"init_from_step": start} if start else {})
        stages.append({"run": record.get("run", run.name), "step_offset_in_chain": offset, "curve": record["curve"],
                       "parts": record.get("parts", []), "settings": settings})
    return stages


def plot(stages: list[dict], names: list[str], path: Path, side_by_side: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.4))
    for stage, name in zip(stages, names):
        off = stage["step_offset_in_chain"]
        ax.plot([off + s for s, _ in stage["curve"]], [v for _, v in stage["curve"]], label=name, lw=0.9)
    chained = len(stages) > 1 and not side_by_side
    title = ("LIBERO-object: each stage from the last one's save" if chained else
             "LIBERO-object: runs side by side" if side_by_side else "LIBERO-object: training loss")
    ax.set(xlabel="step, over the chain" if chained else "step", ylabel="flow-matching loss (one batch)", yscale="log",
           title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path,
                   help="cofact-train-libero run directories (or loss_NAME.json files this tool wrote), in chain order")
    p.add_argument("--names", nargs="+", default=None, help="a label per run (default: the folder names)")
    p.add_argument("--side-by-side", action="store_true", help="runs trained apart: each from step 0 (loss_runs.png)")
    p.add_argument("--out", type=Path, required=True,
                   help="writes loss_chain.png (loss_runs.png side by side) and loss_NAME.json here")
    args = p.parse_args(argv)
    names = args.names or [r.name for r in args.runs]
    if len(names) != len(args.runs):
        sys.exit(f"libero_loss_chain: {len(args.runs)} runs but {len(names)} --names")
    missing = [str(r) for r in args.runs if not loss_file(r).is_file()]
    if missing:
        sys.exit(f"libero_loss_chain: no loss.json in {', '.join(missing)} (a cofact-train-libero run directory)")
    try:
        stages = chain(args.runs, args.side_by_side)
    except ValueError as exc:
        sys.exit(f"libero_loss_chain: {exc}")
    args.out.mkdir(parents=True, exist_ok=True)
    for stage, name in zip(stages, names):
        (args.out / f"loss_{name}.json").write_text(json.dumps(stage, indent=1) + "\n")
    figure = args.out / ("loss_runs.png" if args.side_by_side else "loss_chain.png")
    plot(stages, names, figure, args.side_by_side)
    print(f"wrote {figure} and {len(stages)} curves")
    return 0


if __name__ == "__main__":
    sys.exit(main())
