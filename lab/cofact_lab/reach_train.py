"""`cofact-train-reach`: train a small pi0.5 (cofact_pi05) from scratch on the reaching world, with
lerobot's own trainer, and assemble a checkpoint cofact-serve loads.

  1. the scripted expert's demonstrations as a local LeRobotDataset (cofact-make-reach-dataset);
  2. `lerobot-train --policy.type=cofact_pi05 ...` (found through the lerobot_policy_cofact plugin),
     offline, seeded; CCR and language dropout in the training forward unless --no-cofact;
  3. DIR/checkpoint: lerobot's pretrained_model plus the tokenizer and the world it was trained on,
     and DIR/loss.json + loss.png (the training curve).

    cofact-train-reach --out runs/base --confounder-rate 0 --n-colours 2 --no-cofact --save-every 200 --until-probe 0.8
    cofact-train-reach --out runs/reach --init-from runs/base/checkpoint --confounder-rate 1.0 --n-colours 2 --steps 600

With --save-every, every checkpoint lerobot-train saves is probed (the word-swap probe, reach_probe.py), the
results go to DIR/probe.json, and each save is assembled as a servable checkpoint in DIR/saves/STEP;
--until-probe P stops training at the first save whose probe reaches P, and that checkpoint is the run's.
--init-from fine-tunes a checkpoint (lerobot-train --policy.path) instead of training from scratch, as the
paper fine-tunes a pretrained pi0.5. --resume-from RUN/train/checkpoints/STEP goes on with a run from one of its
saves (lerobot-train --resume: its optimizer, schedule and data order) up to --stop-at, on the run's own
demonstrations, e.g. with finer saves than the run had:

    cofact-train-reach --out runs/base_fine --resume-from runs/base/train/checkpoints/000200 --save-every 10 \
        --stop-at 300 --confounder-rate 0 --n-colours 2 --no-cofact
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

from cofact_lab.reach_dataset import add_world_arguments, world_from_args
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


def lerobot_train_args(dataset: Path, out: Path, args: argparse.Namespace, world: WorldConfig,
                       init: Path | None = None) -> list[str]:
    s = world.image_size
    # from scratch: the model's shape; fine-tuning: the shape (and processors) come with the checkpoint
    policy = [f"--policy.path={init}"] if init else [
        "--policy.type=cofact_pi05", f"--policy.model_dimensions={json.dumps(REACH_DIMENSIONS)}",
        f"--policy.image_resolution=[{s},{s}]", f"--policy.chunk_size={world.chunk}",
        f"--policy.n_action_steps={world.chunk}",
        # the loss ignores padded action dims, and the state is written into the prompt: no padding
        "--policy.max_action_dim=2", "--policy.max_state_dim=2", "--policy.tokenizer_max_length=32",
        f"--policy.wire_keys={json.dumps(REACH_WIRE_KEYS)}"]
    return [
        f"--dataset.repo_id={DATASET_REPO_ID}", f"--dataset.root={dataset}", *policy,
        f"--policy.train_ccr={str(not args.no_cofact).lower()}",
        f"--policy.language_dropout={0.0 if args.no_cofact else args.language_dropout}",
        f"--policy.cofact_beta={args.beta}",
        f"--policy.device={args.device}", "--policy.push_to_hub=false", "--wandb.enable=false",
        "--num_workers=0", f"--batch_size={args.batch_size}", f"--steps={args.steps}",
        f"--log_freq={args.log_freq}", f"--save_freq={args.save_every or args.steps}", f"--output_dir={out}",
        f"--seed={args.seed}",
        f"--policy.optimizer_lr={args.lr}", f"--policy.scheduler_warmup_steps={min(200, args.steps // 10)}",
        f"--policy.scheduler_decay_steps={args.steps}", f"--policy.scheduler_decay_lr={args.lr / 20}",
    ]



def dataset_differs(root: Path, world: WorldConfig, episodes: int, seed: int) -> list[str]:
    """What of world, seed, count and format the demonstrations in ROOT do not share (["dataset"]: none there)."""
    from cofact_lab.reach_dataset import FORMAT

    meta = root / "cofact_world.json"
    if not meta.is_file():
        return ["dataset"]
    saved = json.loads(meta.read_text())
    want = {"world": json.loads(json.dumps(asdict(world))), "seed": seed, "episodes": episodes, "format": FORMAT}
    return [k for k, v in want.items() if saved.get(k) != v]


def ensure_dataset(root: Path, world: WorldConfig, episodes: int, seed: int) -> Path:
    """The demonstrations for this world and seed; rewritten when what is on disk differs."""
    from cofact_lab.reach_dataset import write_reach_dataset

    if (root / "cofact_world.json").is_file():
        if not dataset_differs(root, world, episodes, seed):
            print(f"dataset: reusing {root}", flush=True)
            return root
        shutil.rmtree(root)
    print(f"dataset: {episodes} expert episodes -> {root}", flush=True)
    write_reach_dataset(root, episodes, world, seed=seed)
    return root


def lerobot_resume_args(checkpoint: Path, dataset: Path, out: Path, args: argparse.Namespace) -> list[str]:
    """lerobot-train --resume from one of its own checkpoints: the run's config, optimizer, schedule (its --steps
    kept, as lerobot's cosine schedule rescales to a shorter run) and data order; only the saves and logs differ."""
    return [f"--config_path={checkpoint / 'pretrained_model' / 'train_config.json'}", "--resume=true",
            f"--dataset.root={dataset}", f"--output_dir={out}", f"--save_freq={args.save_every}",
            f"--log_freq={args.log_freq}"]


def resumed_run(checkpoint: Path, world: WorldConfig, args: argparse.Namespace) -> tuple[Path, int]:
    """The demonstrations and the step of the run that wrote lerobot checkpoint RUN/train/checkpoints/STEP; the run's
    world, seed, count and loss must be this command's (it goes on with that run, on the same data)."""
    state = checkpoint / "training_state" / "training_step.json"
    config = checkpoint / "pretrained_model" / "train_config.json"
    if not (state.is_file() and config.is_file()):
        raise RuntimeError(f"--resume-from {checkpoint}: not a lerobot-train checkpoint (RUN/train/checkpoints/STEP "
                           "with pretrained_model/ and training_state/)")
    dataset = checkpoint.resolve().parents[2] / "dataset"
    differ = dataset_differs(dataset, world, args.episodes, args.seed)
    saved = json.loads(config.read_text())
    policy, info = saved["policy"], run_info(args)
    # the training record names this command's settings: they must be the resumed run's
    for flag, theirs, ours in (("--no-cofact", policy.get("train_ccr"), info["train_ccr"]),
                               ("--language-dropout", policy.get("language_dropout"), info["language_dropout"]),
                               ("--beta", policy.get("cofact_beta"), info["cofact_beta"]),
                               ("--lr", policy.get("optimizer_lr"), info["lr"]),
                               ("--batch-size", saved.get("batch_size"), info["batch_size"])):
        if theirs != ours:
            differ.append(flag)
    if differ:
        raise RuntimeError(f"--resume-from {checkpoint}: that run trained otherwise ({', '.join(differ)} differ "
                           f"from {dataset}); pass its own flags")
    return dataset, int(json.loads(state.read_text())["step"])


def prepare_init(ckpt: str, dest: Path, world: WorldConfig) -> Path:
    """A copy of the checkpoint to fine-tune that lerobot-train can load: its tokenizer step names the
    checkpoint's own tokenizer directory (a bundled-style checkpoint's names none). The checkpoint's world
    must be this run's, but for the confounder rate."""
    from cofact_server.model.checkpoints.loading import (
        PREPROCESSOR_FILE,
        TOKENIZER_DIR,
        resolve_checkpoint,
        training_record,
    )

    src = resolve_checkpoint(ckpt)
    if not (src / "model.safetensors").is_file():
        raise RuntimeError(f"--init-from {ckpt}: not a checkpoint directory")
    trained = (training_record(src) or {}).get("world")
    if trained:
        here = {k: v for k, v in json.loads(json.dumps(asdict(world))).items() if k != "confounder_rate"}
        differ = sorted(k for k, v in here.items() if trained.get(k) != v)
        if differ:
            raise RuntimeError(f"--init-from {ckpt} was trained on another world ({', '.join(differ)} differ); "
                               "pass the same world flags")
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("train_config.json"))
    if not (dest / TOKENIZER_DIR).is_dir():  # a save of lerobot-train's own (checkpoints/N/pretrained_model)
        from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer, save_tokenizer

        save_tokenizer(build_tokenizer(REACH_DIMENSIONS["vocab_size"]), dest / TOKENIZER_DIR)
    pre = json.loads((dest / PREPROCESSOR_FILE).read_text())
    for step in pre["steps"]:
        if step.get("registry_name") == "tokenizer_processor":
            step.setdefault("config", {})["tokenizer_name"] = str((dest / TOKENIZER_DIR).resolve())
    (dest / PREPROCESSOR_FILE).write_text(json.dumps(pre, indent=2) + "\n")
    return dest


class SaveProber:
    """Probes each checkpoint lerobot-train saves (in the order saved), remembers the results, and assembles
    each save as a checkpoint cofact-serve and the reach client can use as it is (saves/STEP)."""

    def __init__(self, train_dir: Path, world: WorldConfig, record: Path, until: float | None,
                 info: dict | None = None, stop_at: int | None = None):
        self.train_dir, self.world, self.record, self.until, self.stop_at = train_dir, world, record, until, stop_at
        self.info = info or {}
        self.results: dict[int, dict] = {}
        self.passed_at: int | None = None
        self.why = ""

    def poll(self) -> None:
        from cofact_lab.reach_probe import probe_checkpoint, saved_checkpoints

        for step, path in saved_checkpoints(self.train_dir):
            if step in self.results:
                continue
            r = probe_checkpoint(path, self.world)
            self.results[step] = vars(r)
            print(f"  probe at step {step}: {r.line()}", flush=True)
            self.record.write_text(json.dumps({str(k): v for k, v in sorted(self.results.items())}, indent=1) + "\n")
            assemble_checkpoint(self.train_dir, self.record.parent / "saves" / str(step), self.world,
                                {**self.info, "steps": step, "probe": vars(r)}, step)
            if self.until is not None and self.passed_at is None and r.swap_changes_pick >= self.until:
                self.passed_at, self.why = step, f"probe passed {self.until:.0%}"
                return  # later saves are past the stopping point
            if self.stop_at is not None and self.passed_at is None and step >= self.stop_at:
                self.passed_at, self.why = step, f"--stop-at {self.stop_at}"
                return


def run_lerobot_train(cli_args: list[str], log_file: Path, threads: int | None,
                      log_freq: int, prober: SaveProber | None = None, first_step: int = 0) -> list[tuple[int, float]]:
    """lerobot-train in a subprocess (its own progress bar on the console); returns (step, loss) pairs, counted
    from first_step (a resumed run's).

    With a prober, each saved checkpoint is probed as it appears; once the prober's bar is passed,
    lerobot-train is stopped."""
    exe = Path(sys.executable).with_name("lerobot-train")
    cmd = [str(exe) if exe.exists() else "lerobot-train", *cli_args]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    curve: list[tuple[int, float]] = []
    stopping = False
    with open(log_file, "w") as log, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                                      env=env, text=True, bufsize=1) as proc:
        for line in proc.stdout:  # to its end: what lerobot wrote before it stopped stays in the log
            log.write(line)
            m = LOSS_LINE.search(line)
            if m:
                curve.append((first_step + (len(curve) + 1) * log_freq, float(m.group(1))))
                print(f"  step {curve[-1][0]}  loss {curve[-1][1]:.4f}", flush=True)
            if prober is not None and m and not stopping:  # a cheap look for a new save at every log line
                prober.poll()
                if prober.passed_at is not None:
                    print(f"  {prober.why} at step {prober.passed_at}: stopping", flush=True)
                    proc.terminate()
                    stopping = True
        rc = proc.wait()
    if stopping:  # the run's curve ends at its checkpoint, not where lerobot-train was stopped
        curve = [c for c in curve if c[0] <= prober.passed_at]
    if prober is not None and prober.passed_at is None:
        prober.poll()  # the final save
    if rc != 0 and not (prober is not None and prober.passed_at is not None):
        tail = "".join(log_file.read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(f"lerobot-train failed (exit {rc}); see {log_file}:\n{tail}")
    return curve


def assemble_checkpoint(train_dir: Path, dest: Path, world: WorldConfig, info: dict, step: int | None = None) -> Path:
    """DEST: lerobot's pretrained_model of the final save (or of `step`) plus the tokenizer and the world."""
    from cofact_lab.reach_probe import saved_checkpoints
    from cofact_server.model.checkpoints.loading import TRAINING_RECORD
    from cofact_server.model.lerobot_type.word_tokenizer import build_tokenizer, save_tokenizer

    src = dict(saved_checkpoints(train_dir))[step] if step is not None else \
        train_dir / "checkpoints" / "last" / "pretrained_model"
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
    resume = Path(args.resume_from) if args.resume_from else None
    init = prepare_init(args.init_from, out / "init", world) if args.init_from else None
    # a resumed run goes on with the other run's own demonstrations (checked to be this command's)
    dataset, first_step = resumed_run(resume, world, args) if resume else \
        (ensure_dataset(out / "dataset", world, args.episodes, args.seed), 0)
    train_dir = out / "train"
    if train_dir.exists():  # lerobot-train refuses an existing output directory unless resuming
        shutil.rmtree(train_dir)
    prober = SaveProber(train_dir, world, out / "probe.json", args.until_probe, run_info(args), args.stop_at) \
        if args.save_every else None
    t0 = time.perf_counter()
    what = f"resuming {resume} at step {first_step} up to step {args.stop_at}" if resume else \
        f"{'fine-tuning ' + str(args.init_from) + ' for' if init else 'training'} {args.steps} steps"
    print(f"{what} at batch {args.batch_size} on {args.device} "
          f"({'plain pi0.5 loss' if args.no_cofact else f'CCR beta={args.beta}, language dropout '
              f'{args.language_dropout}'})",
          flush=True)
    cli = lerobot_resume_args(resume, dataset, train_dir, args) if resume else \
        lerobot_train_args(dataset, train_dir, args, world, init)
    curve = run_lerobot_train(cli, out / "train.log", args.threads, args.log_freq, prober, first_step)
    minutes = (time.perf_counter() - t0) / 60
    stop = prober.passed_at if prober is not None else None
    info = {**run_info(args), "steps": stop or args.steps, "train_minutes": round(minutes, 2),
            "probe": prober.results.get(stop or max(prober.results, default=-1)) if prober else None}
    ckpt = assemble_checkpoint(train_dir, out / "checkpoint", world, info, stop)
    (out / "loss.json").write_text(json.dumps({"curve": curve, **info,
                                               "probes": prober.results if prober else None}, indent=1) + "\n")
    if curve:
        plot_curve(curve, out / "loss.png", f"cofact-train-reach (confounder rate {world.confounder_rate})")
    if not (args.keep_train_dir or args.save_every):
        shutil.rmtree(train_dir)
    first, last = (curve[0][1], curve[-1][1]) if curve else (float("nan"), float("nan"))
    print(f"trained in {minutes:.1f} min; loss {first:.4f} -> {last:.4f}; checkpoint {ckpt}", flush=True)
    return ckpt


def run_info(args: argparse.Namespace) -> dict:
    """What the training record says of how a run was trained."""
    return {"seed": args.seed, "steps": args.steps, "batch_size": args.batch_size, "episodes": args.episodes,
            "train_ccr": not args.no_cofact, "language_dropout": 0.0 if args.no_cofact else args.language_dropout,
            "cofact_beta": args.beta, "lr": args.lr, "device": args.device,
            "init_from": _init_record(args.init_from) if args.init_from else None,
            **({"resumed_from": str(args.resume_from)} if args.resume_from else {})}


def _init_record(ckpt: str) -> dict:
    """What a fine-tune started from: the checkpoint's path and its own training record."""
    from cofact_server.model.checkpoints.loading import resolve_checkpoint, training_record

    src = resolve_checkpoint(ckpt)
    record = training_record(src) or {}
    return {"path": str(ckpt), **{k: record.get(k) for k in ("steps", "seed", "train_ccr", "probe") if k in record},
            "confounder_rate": (record.get("world") or {}).get("confounder_rate")}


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
                   help="keep lerobot's checkpoints every N steps and probe each (implies --keep-train-dir)")
    p.add_argument("--until-probe", type=float, default=None,
                   help="with --save-every: stop at the first save whose word-swap probe reaches this share")
    p.add_argument("--init-from", default=None,
                   help="fine-tune this checkpoint (a directory or bundled name) instead of training from scratch")
    p.add_argument("--resume-from", type=Path, default=None,
                   help="go on with the run that saved this lerobot checkpoint (RUN/train/checkpoints/STEP), with "
                        "its optimizer, schedule and data; needs --save-every and --stop-at")
    p.add_argument("--stop-at", type=int, default=None, help="with --save-every: stop once the save at this step "
                                                             "is probed")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    if args.until_probe is not None and not args.save_every:
        p.error("--until-probe needs --save-every (the probe runs on each save)")
    if args.stop_at is not None and not args.save_every:
        p.error("--stop-at needs --save-every (the run stops at a save)")
    if args.resume_from and (args.init_from or args.stop_at is None):
        p.error("--resume-from needs --stop-at and no --init-from (it goes on with that run's own model)")
    try:
        train(args)
    except RuntimeError as exc:
        sys.exit(f"cofact-train-reach: {exc}")


if __name__ == "__main__":
    main()
