"""`cofact-train-reach`: train a small pi0.5 (cofact_pi05) from scratch on the reaching world, with
lerobot's own trainer, and assemble a checkpoint cofact-serve loads.

  1. the scripted expert's demonstrations as a local LeRobotDataset (cofact-make-reach-dataset);
  2. `lerobot-train --policy.type=cofact_pi05 ...` (found through the lerobot_policy_cofact plugin),
     offline, seeded; CCR and language dropout in the training forward unless --no-cofact;
  3. DIR/checkpoint: lerobot's pretrained_model plus the tokenizer and the world it was trained on,
     and DIR/loss.json + loss.png (the training curve).

    cofact-train-reach --out runs/reach --confounder-rate 0.6 --steps 1800
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from cofact_sim.reach_dataset import add_world_arguments, world_from_args
from cofact_sim.reach_world import WorldConfig

# 1.2 M parameters: VLM width 128 x 4 layers, expert width 64, SigLIP 3 layers with 8x8 patches on 64x64.
REACH_DIMENSIONS = {
    "vlm": {"width": 128, "depth": 4, "mlp_dim": 256, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16},
    "expert": {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 8, "num_kv_heads": 1, "head_dim": 16},
    "vision": {"hidden_size": 64, "num_hidden_layers": 3, "num_attention_heads": 4, "intermediate_size": 128,
               "patch_size": 8},
    "vocab_size": 512,
}
DATASET_REPO_ID = "local/cofact_reach"
REACH_WIRE_KEYS = {"observation/image": "observation.image", "observation/state": "observation.state"}
# lerobot-train logs every log_freq steps as "step:1K smpl:... loss:0.123 ..." (the step rounded)
LOSS_LINE = re.compile(r"\bstep:\S+\s.*?\bloss:([0-9.eE+-]+)")


def lerobot_train_args(dataset: Path, out: Path, args: argparse.Namespace, world: WorldConfig) -> list[str]:
    s = world.image_size
    return [
        f"--dataset.repo_id={DATASET_REPO_ID}", f"--dataset.root={dataset}",
        "--policy.type=cofact_pi05", f"--policy.model_dimensions={json.dumps(REACH_DIMENSIONS)}",
        f"--policy.image_resolution=[{s},{s}]", f"--policy.chunk_size={world.chunk}",
        f"--policy.n_action_steps={world.chunk}",
        # the loss ignores padded action dims, and the state is written into the prompt: no padding
        "--policy.max_action_dim=2", "--policy.max_state_dim=2", "--policy.tokenizer_max_length=32",
        f"--policy.wire_keys={json.dumps(REACH_WIRE_KEYS)}",
        f"--policy.train_ccr={str(not args.no_cofact).lower()}",
        f"--policy.language_dropout={0.0 if args.no_cofact else args.language_dropout}",
        f"--policy.cofact_beta={args.beta}",
        f"--policy.device={args.device}", "--policy.push_to_hub=false", "--wandb.enable=false",
        "--num_workers=0", f"--batch_size={args.batch_size}", f"--steps={args.steps}",
        f"--log_freq={args.log_freq}", f"--save_freq={args.save_every or args.steps}", f"--output_dir={out}", f"--seed={args.seed}",
        f"--policy.optimizer_lr={args.lr}", f"--policy.scheduler_warmup_steps={min(200, args.steps // 10)}",
        f"--policy.scheduler_decay_steps={args.steps}", f"--policy.scheduler_decay_lr={args.lr / 20}",
    ]



def ensure_dataset(root: Path, world: WorldConfig, episodes: int, seed: int) -> Path:
    """The demonstrations for this world and seed; rewritten when what is on disk differs."""
    from cofact_sim.reach_dataset import FORMAT, write_reach_dataset

    meta = root / "cofact_world.json"
    if meta.is_file():
        saved = json.loads(meta.read_text())
        if saved.get("world") == json.loads(json.dumps(asdict(world))) and saved.get("seed") == seed \
                and saved.get("episodes") == episodes and saved.get("format") == FORMAT:
            print(f"dataset: reusing {root}", flush=True)
            return root
        shutil.rmtree(root)
    print(f"dataset: {episodes} expert episodes -> {root}", flush=True)
    write_reach_dataset(root, episodes, world, seed=seed)
    return root


def run_lerobot_train(cli_args: list[str], log_file: Path, threads: int | None,
                      log_freq: int) -> list[tuple[int, float]]:
    """lerobot-train in a subprocess (its own progress bar on the console); returns (step, loss) pairs."""
    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [str(exe) if exe.exists() else "lerobot-train", *cli_args]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    curve: list[tuple[int, float]] = []
    with open(log_file, "w") as log, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                                      env=env, text=True, bufsize=1) as proc:
        for line in proc.stdout:
            log.write(line)
            m = LOSS_LINE.search(line)
            if m:
                curve.append(((len(curve) + 1) * log_freq, float(m.group(1))))
                print(f"  step {curve[-1][0]}  loss {curve[-1][1]:.4f}", flush=True)
        rc = proc.wait()
    if rc != 0:
        tail = "".join(log_file.read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(f"lerobot-train failed (exit {rc}); see {log_file}:\n{tail}")
    return curve


def assemble_checkpoint(train_dir: Path, dest: Path, world: WorldConfig, info: dict) -> Path:
    from cofact_server.checkpoint import TRAINING_RECORD
    from cofact_server.tokenizer import build_tokenizer, save_tokenizer

    src = train_dir / "checkpoints" / "last" / "pretrained_model"
    if not (src / "model.safetensors").is_file():
        raise RuntimeError(f"{src}: lerobot-train wrote no final checkpoint")
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("train_config.json"))
    save_tokenizer(build_tokenizer(REACH_DIMENSIONS["vocab_size"]), dest / "tokenizer")
    (dest / TRAINING_RECORD).write_text(json.dumps({"world": asdict(world), **info}, indent=2) + "\n")
    return dest


def plot_curve(curve: list[tuple[int, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([s for s, _ in curve], [v for _, v in curve])
    ax.set(xlabel="step", ylabel="flow-matching loss", yscale="log", title=title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def train(args: argparse.Namespace) -> Path:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = world_from_args(args)
    dataset = ensure_dataset(out / "dataset", world, args.episodes, args.seed)
    train_dir = out / "train"
    if train_dir.exists():  # lerobot-train refuses an existing output directory unless resuming
        shutil.rmtree(train_dir)
    t0 = time.perf_counter()
    print(f"training {args.steps} steps at batch {args.batch_size} on {args.device} "
          f"({'plain pi0.5 loss' if args.no_cofact else f'CCR beta={args.beta}, language dropout {args.language_dropout}'})",
          flush=True)
    curve = run_lerobot_train(lerobot_train_args(dataset, train_dir, args, world), out / "train.log", args.threads,
                              args.log_freq)
    minutes = (time.perf_counter() - t0) / 60
    info = {"seed": args.seed, "steps": args.steps, "batch_size": args.batch_size, "episodes": args.episodes,
            "train_ccr": not args.no_cofact, "language_dropout": 0.0 if args.no_cofact else args.language_dropout,
            "cofact_beta": args.beta, "lr": args.lr, "train_minutes": round(minutes, 2), "device": args.device}
    ckpt = assemble_checkpoint(train_dir, out / "checkpoint", world, info)
    (out / "loss.json").write_text(json.dumps({"curve": curve, **info}, indent=1) + "\n")
    if curve:
        plot_curve(curve, out / "loss.png", f"cofact-train-reach (confounder rate {world.confounder_rate})")
    if not (args.keep_train_dir or args.save_every):
        shutil.rmtree(train_dir)
    first, last = (curve[0][1], curve[-1][1]) if curve else (float("nan"), float("nan"))
    print(f"trained in {minutes:.1f} min; loss {first:.4f} -> {last:.4f}; checkpoint {ckpt}", flush=True)
    return ckpt


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="run directory (dataset/, checkpoint/, loss.png, ...)")
    p.add_argument("--seed", type=int, default=0, help="seeds the demonstrations and lerobot-train")
    p.add_argument("--episodes", type=int, default=1500, help="expert demonstrations")
    p.add_argument("--steps", type=int, default=1800)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (cosine decay to lr/20)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: all cores)")
    p.add_argument("--log-freq", type=int, default=100)
    p.add_argument("--no-cofact", action="store_true", help="plain pi0.5 training: no CCR, no language dropout")
    p.add_argument("--language-dropout", type=float, default=0.1)
    p.add_argument("--beta", type=float, default=0.15, help="CCR strength in the training forward")
    add_world_arguments(p, n_objects=2, n_colours=3, layout="slots", confounder_rate=0.6)
    p.add_argument("--keep-train-dir", action="store_true", help="keep lerobot-train's own output directory")
    p.add_argument("--save-every", type=int, default=None,
                   help="also keep lerobot's checkpoints every N steps (implies --keep-train-dir)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        train(args)
    except RuntimeError as exc:
        sys.exit(f"cofact-train-reach: {exc}")


if __name__ == "__main__":
    main()
