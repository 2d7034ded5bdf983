"""`cofact-train-libero`: train a small pi0.5 (cofact_pi05) from scratch on the scripted expert's LIBERO-object
demonstrations (cofact-make-libero-dataset) with lerobot's own trainer, through the lerobot_policy_cofact plugin.

    cofact-train-libero --dataset runs/libero/object01/lerobot --out runs/libero/train_plain --steps 6000

Every --save-every steps lerobot-train saves RUN/train/checkpoints/STEP; its pretrained_model is a checkpoint
cofact-serve loads as it is (the word-level tokenizer needs no files). The same command again goes on from the
last save (lerobot-train --resume: optimizer, schedule and data order), so a stop at any point loses at most
--save-every steps. RUN/loss.json and RUN/loss.png hold the curve over all the run's parts, RUN/train.log
lerobot's own log.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from cofact_lab.libero_dataset import IMAGE_KEY, REPO_ID, WRIST_KEY
from cofact_lab.reach_train import LOSS_LINE, REACH_DIMENSIONS, plot_curve
from cofact_server.model.lerobot_type.state_tokens import STATE_TOKEN_INITS

# The reach model's widths (VLM 128 x 4, expert 64 x 4, SigLIP 64 x 3); 12 px patches on 96 px images give
# 64 tokens per camera.
LIBERO_DIMENSIONS = {**REACH_DIMENSIONS, "vision": {**REACH_DIMENSIONS["vision"], "patch_size": 12}}
LIBERO_WIRE_KEYS = {"observation/image": IMAGE_KEY, "observation/wrist_image": WRIST_KEY,
                    "observation/state": "observation.state"}
CHUNK = 10


def model_dimensions(patch: int, width: int) -> dict:
    """LIBERO_DIMENSIONS with its patch size and, for width != 128, every width scaled with the VLM's: the expert
    and SigLIP at half of it, MLPs at twice their part's width, head_dim with it (8 heads; the expert shares the
    VLM's head_dim, as it attends to the VLM's cache)."""
    base = LIBERO_DIMENSIONS
    k = width / base["vlm"]["width"]
    scaled = {part: {**base[part], "width": int(base[part]["width"] * k), "mlp_dim": int(base[part]["mlp_dim"] * k),
                     "head_dim": int(base[part]["head_dim"] * k)}
              for part in ("vlm", "expert")}
    vision = {**base["vision"], "patch_size": patch, "hidden_size": int(base["vision"]["hidden_size"] * k),
              "intermediate_size": int(base["vision"]["intermediate_size"] * k)}
    return {**base, **scaled, "vision": vision}


def dataset_size(dataset: Path) -> int:
    return json.loads((dataset / "meta" / "info.json").read_text())["features"][IMAGE_KEY]["shape"][0]


def fresh_args(dataset: Path, train_dir: Path, args: argparse.Namespace) -> list[str]:
    s = dataset_size(dataset)
    if args.init_from is not None:  # the save's own model (dimensions, resolution, keys); statistics from DATASET
        model = [f"--policy.path={args.init_from.resolve()}"]
    else:
        dims = model_dimensions(args.patch, args.width)
        model = [
            "--policy.type=cofact_pi05", f"--policy.model_dimensions={json.dumps(dims)}",
            f"--policy.image_resolution=[{s},{s}]", f"--policy.chunk_size={CHUNK}", f"--policy.n_action_steps={CHUNK}",
            # the loss ignores padded action dims, and the state is written into the prompt: no padding
            "--policy.max_action_dim=7", "--policy.max_state_dim=8", "--policy.tokenizer_max_length=40",
            f"--policy.wire_keys={json.dumps(LIBERO_WIRE_KEYS)}",
            f"--policy.state_token_init={args.state_tokens}",
        ]
    return [
        f"--dataset.repo_id={REPO_ID}", f"--dataset.root={dataset}", *model,
        f"--policy.train_ccr={str(args.cofact).lower()}",
        f"--policy.language_dropout={args.language_dropout if args.cofact else 0.0}",
        f"--policy.cofact_beta={args.beta}",
        f"--policy.camera_dropout={args.camera_dropout}",
        f"--policy.device={args.device}", "--policy.push_to_hub=false", "--wandb.enable=false",
        f"--num_workers={args.loader_workers}", f"--batch_size={args.batch_size}", f"--steps={args.steps}",
        f"--log_freq={args.log_freq}", f"--save_freq={args.save_every}", f"--output_dir={train_dir}",
        f"--seed={args.seed}", f"--policy.optimizer_lr={args.lr}",
        f"--policy.scheduler_warmup_steps={min(200, args.steps // 10)}",
        f"--policy.scheduler_decay_steps={args.steps}", f"--policy.scheduler_decay_lr={args.lr / 20}",
        # lerobot's own image augmentation (up to 3 of colour jitter, sharpness and a small random affine a frame)
        f"--dataset.image_transforms.enable={str(args.augment).lower()}",
    ]


def resume_args(last: Path, train_dir: Path, args: argparse.Namespace) -> list[str]:
    return [f"--config_path={last / 'pretrained_model' / 'train_config.json'}", "--resume=true",
            f"--output_dir={train_dir}", f"--log_freq={args.log_freq}", f"--save_freq={args.save_every}",
            f"--num_workers={args.loader_workers}",
            f"--steps={args.steps}"]  # a longer --steps extends the run (the schedule stays the saved one)


def last_save(train_dir: Path) -> tuple[Path, int] | None:
    last = train_dir / "checkpoints" / "last"
    state = last / "training_state" / "training_step.json"
    return (last, int(json.loads(state.read_text())["step"])) if state.is_file() else None


def train(args: argparse.Namespace) -> None:
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    train_dir = out / "train"
    resumed = last_save(train_dir)
    curve_file = out / "loss.json"
    record = json.loads(curve_file.read_text()) if curve_file.is_file() else {"curve": [], "parts": []}
    if resumed:
        last, first_step = resumed
        cli = resume_args(last, train_dir, args)
        record["curve"] = [c for c in record["curve"] if c[0] <= first_step]  # steps after the save are redone
        print(f"resuming {train_dir} from step {first_step}", flush=True)
    else:
        if train_dir.exists():  # a run stopped before its first save: nothing to resume
            import shutil

            shutil.rmtree(train_dir)
        first_step = 0
        cli = fresh_args(args.dataset.resolve(), train_dir, args)
        record = {"curve": [], "parts": [], "dataset": str(args.dataset), "settings": vars_json(args)}
    exe = Path(sys.executable).with_name("lerobot-train")
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false", OMP_NUM_THREADS=str(args.threads),
               MKL_NUM_THREADS=str(args.threads))
    part = {"from_step": first_step, "started": time.strftime("%Y-%m-%d %H:%M:%S"), "threads": args.threads}
    record["parts"].append(part)
    t0 = time.perf_counter()
    n_logged = 0
    with open(out / "train.log", "a") as log, subprocess.Popen(
            [str(exe) if exe.exists() else "lerobot-train", *cli], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=env, text=True, bufsize=1) as proc:
        for line in proc.stdout:
            log.write(line)
            log.flush()
            m = LOSS_LINE.search(line)
            if m:
                n_logged += 1
                record["curve"].append([first_step + n_logged * args.log_freq, float(m.group(1))])
                part["seconds"] = round(time.perf_counter() - t0, 1)
                part["to_step"] = record["curve"][-1][0]
                curve_file.write_text(json.dumps(record, indent=1) + "\n")
                print(f"step {record['curve'][-1][0]}  loss {record['curve'][-1][1]:.4f}  "
                      f"({part['seconds'] / max(1, part['to_step'] - first_step):.2f} s/step)", flush=True)
                if n_logged % max(1, args.save_every // args.log_freq) == 0:
                    plot_curve(record["curve"], out / "loss.png", "cofact-train-libero (LIBERO-object)")
        rc = proc.wait()
    part["seconds"] = round(time.perf_counter() - t0, 1)
    curve_file.write_text(json.dumps(record, indent=1) + "\n")
    if record["curve"]:
        plot_curve(record["curve"], out / "loss.png", "cofact-train-libero (LIBERO-object)")
    if rc != 0:
        sys.exit(f"cofact-train-libero: lerobot-train exited {rc}; see {out / 'train.log'}")


def vars_json(args: argparse.Namespace) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True, help="the LeRobotDataset (RECORDING/lerobot)")
    p.add_argument("--out", type=Path, required=True, help="run directory; an existing one is resumed")
    p.add_argument("--init-from", type=Path, default=None, metavar="SAVE",
                   help="start from this save's weights (a pretrained_model directory, or a bundled checkpoint's name "
                        "such as libero-object) instead of from scratch")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (cosine decay to lr/20)")
    p.add_argument("--patch", type=int, default=LIBERO_DIMENSIONS["vision"]["patch_size"], help="SigLIP patch size")
    p.add_argument("--width", type=int, default=LIBERO_DIMENSIONS["vlm"]["width"],
                   help="the VLM's width; the expert's and SigLIP's scale with it (half of it each)")
    p.add_argument("--save-every", type=int, default=250)
    p.add_argument("--log-freq", type=int, default=25)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--loader-workers", type=int, default=0,
                   help="data-loading processes beside the training one (lerobot-train's --num_workers; 0: in it)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cofact", action="store_true", help="the CofactVLA recipe: CCR and language dropout in training")
    p.add_argument("--language-dropout", type=float, default=0.1)
    p.add_argument("--beta", type=float, default=0.15, help="CCR strength in the training forward")
    p.add_argument("--camera-dropout", type=float, default=0.0, metavar="P",
                   help="share of training samples whose cameras are masked out (the policy then acts from its "
                        "state and instruction)")
    p.add_argument("--state-tokens", choices=STATE_TOKEN_INITS, default="random",
                   help="how a model from scratch starts the state's bin-number tokens: ordered (ordinal) or random")
    p.add_argument("--augment", action="store_true",
                   help="lerobot's image transforms on every training frame (kept by a resumed run)")
    args = p.parse_args(argv)
    if not (args.dataset / "meta" / "info.json").is_file():
        sys.exit(f"cofact-train-libero: {args.dataset} is not a LeRobotDataset (no meta/info.json)")
    if args.init_from is not None and args.state_tokens != "random":
        sys.exit("cofact-train-libero: --state-tokens starts a model from scratch; --init-from takes the save's tokens")
    if args.init_from is not None:
        from cofact_server.model.checkpoints.loading import BUNDLED

        if not args.init_from.exists() and str(args.init_from) in BUNDLED:  # a bundled checkpoint by its name
            args.init_from = BUNDLED[str(args.init_from)]
        config = args.init_from / "config.json"
        if not config.is_file():
            sys.exit(f"cofact-train-libero: --init-from {args.init_from} is not a save (no config.json)")
        side = json.loads(config.read_text()).get("image_resolution", [None])[0]
        if side != dataset_size(args.dataset):
            sys.exit(f"cofact-train-libero: --init-from {args.init_from} sees {side} px images, the dataset holds "
                     f"{dataset_size(args.dataset)} px")
    train(args)


if __name__ == "__main__":
    main()
