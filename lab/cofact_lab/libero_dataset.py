"""The scripted expert's LIBERO-object demonstrations as a LeRobotDataset v3 (lerobot's own writer, local
disk, no hub), in LIBERO's conventions as `cofact-client libero` sends them: the agent and wrist views
rendered at 256, rotated 180 degrees and padded to 224 as openpi does, then resized to the model's
resolution with the server's own resize (lerobot's resize_with_pad_torch), the 8-dim state, the 7-dim
action; the benchmark's instruction as the task. Only successful episodes are kept.

    cofact-make-libero-dataset --out runs/libero/dataset --tasks 0,1 --init-states 20-49 --size 96

Every episode attempted, kept or not, is appended to OUT/attempts.jsonl; a rerun of the same command
appends the episodes not yet attempted (a stop loses at most the episode being recorded), and the
dataset on disk is finalised after every kept episode. Episode e of task t starts from the benchmark's
initial state e (e < 50), or with --sampled N from N placements the scene's own initializer samples
(episodes 50, 51, ...; never a benchmark state, so evaluation on states 0-19 stays unseen), with NumPy's
global generator and the environment seeded from (seed, t, e), and the expert's executed action perturbed
by seeded Gaussian noise (--noise; the recorded action is the expert's own), so a recording is
reproducible episode by episode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from cofact_sim import libero_conventions as le

FPS = 20  # LIBERO's control frequency
BENCHMARK_STATES = 50  # LIBERO's fixed initial states per task; episode ids from here are sampled placements
REPO_ID = "local/cofact_libero_object"
FORMAT = 1
IMAGE_KEY, WRIST_KEY = "observation.images.image", "observation.images.wrist_image"
STATE_NAMES = ["x", "y", "z", "ax", "ay", "az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]


def features(size: int, videos: bool) -> dict:
    image = {"dtype": "video" if videos else "image", "shape": (size, size, 3),
             "names": ["height", "width", "channels"]}
    return {IMAGE_KEY: image, WRIST_KEY: dict(image),
            "observation.state": {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
            "action": {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES}}


def model_view(image_224: np.ndarray, size: int) -> np.ndarray:
    """A 224 image as the client sends it -> the model's `size`, resized as the server resizes it."""
    import torch
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    if size == image_224.shape[0]:
        return image_224
    t = torch.from_numpy(np.ascontiguousarray(image_224)).permute(2, 0, 1)[None].float() / 255.0
    out = resize_with_pad_torch(t, size, size)[0].permute(1, 2, 0).clamp(0, 1)
    return (out * 255.0).round().to(torch.uint8).numpy()


def frame(obs: dict, action: np.ndarray, size: int, task: str) -> dict:
    agent, wrist = le.camera_images(obs)
    return {IMAGE_KEY: model_view(agent, size), WRIST_KEY: model_view(wrist, size),
            "observation.state": le.robot_state(obs), "action": np.asarray(action, dtype=np.float32), "task": task}


def parse_range(text: str) -> list[int]:
    """"20-49" or "0,3,5" -> ids; "none" -> no ids."""
    ids: list[int] = []
    if text.strip() == "none":
        return ids
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        ids += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    return ids


def episode_seed(seed: int, task_id: int, episode: int) -> int:
    return seed * 1_000_003 + task_id * 1_009 + episode


class NoisyExecution:
    """The expert's action with seeded Gaussian noise on its position delta (DART-style: the states visited
    stray from the expert's path and the recorded labels show the way back)."""

    def __init__(self, std: float, seed: int):
        self.std, self.rng = std, np.random.default_rng(seed)

    def __call__(self, action: np.ndarray, phase: str | None = None) -> np.ndarray:
        out = np.array(action, dtype=float)
        if self.std > 0:
            out[:3] = np.clip(out[:3] + self.rng.normal(0.0, self.std, 3), -1.0, 1.0)
        return out


PUSH_STEPS = (5, 12)  # a push lasts this many steps, drawn per push
PUSH_SPEED = (0.5, 1.0)  # the norm of its executed position delta (1: the expert's full speed, ~1.3 cm a step)
PUSH_PHASES = ("hover", "carry", "lower")  # the hand travelling clear of the table: never while grasping or opening
PUSH_VERTICAL = 0.3  # a push's vertical part is scaled down: mostly off the path sideways, not into the table


class PushedExecution:
    """Pushes: with probability RATE at each step of the expert's travel phases, the executed position delta is
    replaced for a few steps by a seeded push in a random direction, carrying the hand off the expert's path by
    centimetres (as far as a drifting policy strays, where NoisyExecution's noise, which the expert's gain cancels
    at once, strays millimetres); the recorded action stays the expert's own, so its frames show the way back.
    A push ends early when the expert leaves its travel phases. `pushes` counts them; `starts` holds the step (the
    frame, one call a frame) at which each began, so a chunk label that reaches past one can be told apart."""

    def __init__(self, rate: float, seed: int):
        self.rate, self.rng = rate, np.random.default_rng([seed, 1])  # a stream apart from the noise's
        self.left, self.push = 0, np.zeros(3)
        self.calls, self.starts = 0, []

    @property
    def pushes(self) -> int:
        return len(self.starts)

    def __call__(self, action: np.ndarray, phase: str | None = None) -> np.ndarray:
        out = np.array(action, dtype=float)
        self.calls += 1
        if phase not in PUSH_PHASES:
            self.left = 0
            return out
        if self.left == 0 and self.rate > 0 and self.rng.random() < self.rate:
            direction = self.rng.normal(size=3) * np.array([1.0, 1.0, PUSH_VERTICAL])
            speed = self.rng.uniform(*PUSH_SPEED)
            self.push = direction / np.linalg.norm(direction) * speed
            self.left = int(self.rng.integers(PUSH_STEPS[0], PUSH_STEPS[1] + 1))
            self.starts.append(self.calls - 1)
        if self.left > 0:
            self.left -= 1
            out[:3] = self.push
        return out


def record_episode(env, task: le.LiberoTask, episode: int, size: int, noise: float, seed: int, takeover=None,
                   push_rate: float = 0.0):
    """One expert episode; (result, frames, push_frames: the frames at which a push began). The frames are the
    observations after the wait steps, each with the expert's action from it. TAKEOVER, (policy, (first, last)):
    the served policy leads a seeded number of steps first, and only the expert's frames from where it took over
    are recorded. PUSH_RATE: the executed action is pushed off the path (PushedExecution) at this rate a step."""
    from cofact_lab.libero_expert import run_episode

    s = episode_seed(seed, task.task_id, episode)
    np.random.seed(s % 2**32)
    env.seed(s % 2**31)
    frames: list[dict] = []
    noisy, pushed = NoisyExecution(noise, s), PushedExecution(push_rate, s)

    def execute(action, phase):
        return pushed(noisy(action), phase)

    lead = None
    if takeover is not None:
        from cofact_lab.libero_takeover import PolicyLead, lead_steps

        policy, after = takeover
        lead = PolicyLead(policy, task, episode, seed, lead_steps(s, after))
    result = run_episode(env, task, episode, on_step=lambda obs, a: frames.append(frame(obs, a, size,
                                                                                        task.instruction)),
                         execute=execute, lead=lead)
    return result, frames, pushed.starts


def load_attempts(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def settings(args: argparse.Namespace) -> dict:
    out = {"format": FORMAT, "suite": "object", "size": args.size, "noise": args.noise, "seed": args.seed,
           "videos": args.videos, "fps": FPS}
    if getattr(args, "pushes", 0):  # absent when off, so recordings made before pushes existed still resume
        out["pushes"] = {"rate": args.pushes, "steps": list(PUSH_STEPS), "speed": list(PUSH_SPEED)}
    if getattr(args, "takeover_port", None) is not None:  # the policy that led, as its server names it
        out["takeover"] = {"checkpoint": args.takeover_checkpoint, "after": list(args.takeover_after)}
    return out


def takeover_for(args: argparse.Namespace):
    """(policy, range) for record_episode when the recording is the expert taking over from a served policy."""
    if getattr(args, "takeover_port", None) is None:
        return None
    from cofact_lab.libero_takeover import connect

    policy, checkpoint = connect(args.takeover_host, args.takeover_port)
    if checkpoint != args.takeover_checkpoint:
        raise ValueError(f"--takeover-port {args.takeover_port} now serves {checkpoint}, not "
                         f"{args.takeover_checkpoint}")
    return policy, tuple(args.takeover_after)


def open_dataset(root: Path, args: argparse.Namespace):
    """The dataset at ROOT/lerobot to append to (its settings must be this command's), or None when there is
    none yet."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    check_settings(root, args)
    if (root / "lerobot" / "meta" / "info.json").is_file():
        return LeRobotDataset.resume(REPO_ID, root=root / "lerobot")
    return None


def check_settings(root: Path, args: argparse.Namespace) -> None:
    """A ValueError unless ROOT is empty, absent, or a recording made with this command's settings."""
    meta = root / "cofact_libero.json"
    if meta.is_file():
        saved = json.loads(meta.read_text())
        wanted = settings(args)  # both ways: a key the recording has and this command lacks differs too
        differ = {k: saved.get(k) for k in saved.keys() | wanted.keys() if saved.get(k) != wanted.get(k)}
        if differ:
            raise ValueError(f"{root} was recorded with other settings ({', '.join(differ)} differ: {differ}); "
                             "use another --out or the same flags")
    elif root.exists() and any(root.iterdir()):
        raise ValueError(f"{root} exists and is not a recording of this command; use another --out")


def write_global_stats(dataset_root: Path) -> None:
    """State and action statistics over all frames (lerobot's are averages of per-episode quantiles, see
    reach_dataset._write_global_stats)."""
    import pyarrow.parquet as pq

    from cofact_lab.reach_dataset import _write_global_stats

    files = sorted((dataset_root / "data").rglob("*.parquet"))
    cols = ["observation.state", "action"]
    tables = [pq.read_table(f, columns=cols) for f in files]
    _write_global_stats(dataset_root, {c: np.concatenate([np.stack(t.column(c).to_numpy(zero_copy_only=False))
                                                          for t in tables]) for c in cols})


def episode_list(task_ids: list[int], init_states: list[int]) -> list[tuple[int, int]]:
    """(task, episode) in recording order: initial state by initial state, the tasks in turn, so a recording
    stopped early holds every task."""
    return [(t, e) for e in init_states for t in task_ids]


def episode_ids(init_states: str, sampled: int, sampled_from: int = 0) -> list[int]:
    """The episode ids a task records: the benchmark's initial states INIT_STATES ("20-49", "0,3" or "none"),
    then SAMPLED placements from the SAMPLED_FROM-th on (episode ids 50 + SAMPLED_FROM, ...)."""
    ids = parse_range(init_states)
    if any(not 0 <= e < BENCHMARK_STATES for e in ids):
        raise ValueError(f"--init-states {init_states!r}: the benchmark has initial states 0-{BENCHMARK_STATES - 1}")
    if sampled < 0:
        raise ValueError(f"--sampled {sampled}: a number of episodes, 0 or more")
    if sampled_from < 0:
        raise ValueError(f"--sampled-from {sampled_from}: a placement number, 0 or more")
    first = BENCHMARK_STATES + sampled_from
    ids += list(range(first, first + sampled))
    if not ids:
        raise ValueError(f"no episodes to record: --init-states {init_states} and --sampled 0")
    return ids


def record(root: Path, args: argparse.Namespace, episodes: list[tuple[int, int]], position: int = 0,
           write_stats: bool = True) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    dataset = open_dataset(root, args)
    root.mkdir(parents=True, exist_ok=True)
    (root / "cofact_libero.json").write_text(json.dumps(settings(args), indent=2) + "\n")
    attempts_log = root / "attempts.jsonl"
    attempts = load_attempts(attempts_log)
    kept = sum(a["success"] for a in attempts)
    if dataset is not None and dataset.meta.total_episodes != kept:
        raise ValueError(f"{root}: the dataset holds {dataset.meta.total_episodes} episodes but "
                         f"{attempts_log.name} lists {kept} kept; the two disagree")
    done = {(a["task_id"], a["episode"]) for a in attempts}
    todo = [ep for ep in episodes if ep not in done]
    tasks = le.load_suite("object")
    takeover = takeover_for(args) if todo else None
    bar = tqdm(total=len(episodes), initial=len(episodes) - len(todo), desc=f"episodes ({root.name})", unit="ep",
               position=position)
    envs: dict[int, object] = {}  # one scene per task, kept (building one takes seconds)
    for t, e in todo:
        if t not in envs:
            envs[t] = le.make_env(tasks[t], args.seed)
        result, frames, push_frames = record_episode(envs[t], tasks[t], e, args.size, args.noise, args.seed,
                                                     takeover, getattr(args, "pushes", 0.0))
        if result.success:
            if dataset is None:
                dataset = LeRobotDataset.create(repo_id=REPO_ID, root=root / "lerobot", fps=FPS,
                                                features=features(args.size, args.videos),
                                                use_videos=args.videos)
            elif dataset.writer is None:
                dataset = LeRobotDataset.resume(REPO_ID, root=root / "lerobot")
            for f in frames:
                dataset.add_frame(f)
            dataset.save_episode()
            dataset.finalize()  # what is on disk is a whole dataset after every episode
            dataset = LeRobotDataset.resume(REPO_ID, root=root / "lerobot")
        with attempts_log.open("a") as f:
            f.write(json.dumps({**vars(result), "frames": len(frames), "pushes": len(push_frames),
                                "push_frames": push_frames}) + "\n")
        kept += result.success
        bar.update(1)
        bar.set_postfix(task=t, kept=kept)
    bar.close()
    for env in envs.values():
        env.close()
    if takeover is not None:
        takeover[0].close()
    if dataset is not None and write_stats:
        write_global_stats(root / "lerobot")
    return summary(root)


def shard_roots(root: Path) -> list[Path]:
    return sorted((p for p in (root / "shards").glob("*") if p.is_dir()), key=lambda p: int(p.name))


def _record_shard(shard: Path, args: argparse.Namespace, episodes: list[tuple[int, int]], position: int) -> None:
    record(shard, args, episodes, position=position, write_stats=False)


def record_in_workers(root: Path, args: argparse.Namespace, episodes: list[tuple[int, int]], workers: int) -> dict:
    """The episodes not yet attempted in any shard, dealt to WORKERS processes, each recording into its own
    ROOT/shards/K (a whole recording, resumable on its own); then the shards merged into ROOT/lerobot with
    lerobot's merge_datasets, the attempts into ROOT/attempts.jsonl and the statistics over all frames."""
    import multiprocessing
    import shutil
    from concurrent.futures import ProcessPoolExecutor

    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if (root / "lerobot").is_dir() and not (root / "shards").is_dir():
        raise ValueError(f"{root} was recorded in one process; extend it without --workers, or use another --out")
    check_settings(root, args)
    root.mkdir(parents=True, exist_ok=True)
    (root / "cofact_libero.json").write_text(json.dumps(settings(args), indent=2) + "\n")
    done = {(a["task_id"], a["episode"]) for sh in shard_roots(root) for a in load_attempts(sh / "attempts.jsonl")}
    todo = [ep for ep in episodes if ep not in done]
    # shard K takes every WORKERS-th episode still to do (appended to it where a shard K is already on disk)
    jobs = [(root / "shards" / str(k), todo[k::workers]) for k in range(workers) if todo[k::workers]]
    if jobs:
        with ProcessPoolExecutor(len(jobs), mp_context=multiprocessing.get_context("spawn")) as pool:
            for f in [pool.submit(_record_shard, shard, args, eps, k) for k, (shard, eps) in enumerate(jobs)]:
                f.result()  # a shard's error is this command's
    shards = [sh for sh in shard_roots(root) if (sh / "lerobot" / "meta" / "info.json").is_file()]
    attempts = [a for sh in shard_roots(root) for a in load_attempts(sh / "attempts.jsonl")]
    (root / "attempts.jsonl").write_text("".join(json.dumps(a) + "\n" for a in attempts))
    if shards:
        if (root / "lerobot").exists():
            shutil.rmtree(root / "lerobot")  # the merge is rebuilt from the shards, which hold the recording
        merge_datasets([LeRobotDataset(REPO_ID, root=sh / "lerobot") for sh in shards], REPO_ID, root / "lerobot")
        write_global_stats(root / "lerobot")
    return summary(root)


def summary(root: Path) -> dict:
    from cofact_client.paired_stats import wilson

    attempts = load_attempts(root / "attempts.jsonl")
    per_task: dict[int, list[int]] = {}
    led: dict[int, int] = {}  # episodes a leading policy finished itself: no attempt of the expert's
    for a in attempts:
        if a.get("lead_success"):
            led[a["task_id"]] = led.get(a["task_id"], 0) + 1
        else:
            per_task.setdefault(a["task_id"], []).append(bool(a["success"]))
    out = {"episodes": sum(sum(v) for v in per_task.values()),
           "frames": sum(a["frames"] for a in attempts if a["success"]), "per_task": {}}
    took_over = any(a.get("lead_steps") for a in attempts)
    for t in sorted(per_task.keys() | led.keys()):
        v = per_task.get(t, [])
        lo, hi = wilson(sum(v), len(v)) if v else (0.0, 1.0)
        out["per_task"][t] = {"success": sum(v), "n": len(v), "wilson95": [round(lo, 3), round(hi, 3)]}
        if took_over:
            out["per_task"][t]["policy_finished"] = led.get(t, 0)
    size = sum(p.stat().st_size for p in (root / "lerobot").rglob("*") if p.is_file()) if (root / "lerobot").is_dir() \
        else 0
    out["bytes"] = size
    return out


def main(argv: list[str] | None = None) -> None:
    from cofact_sim.libero_cli import parse_tasks

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="run directory: lerobot/ (the dataset), attempts.jsonl")
    p.add_argument("--tasks", default="0,1", help="LIBERO-object task ids: 0,3,5 or 0-4 or all")
    p.add_argument("--init-states", default="20-49",
                   help="the benchmark's initial states to record from (evaluation uses 0.. --episodes-1), "
                        "or none")
    p.add_argument("--sampled", type=int, default=0, metavar="N",
                   help="N more episodes per task from placements the scene samples (episodes 50..49+N)")
    p.add_argument("--sampled-from", type=int, default=0, metavar="K",
                   help="start the sampled placements at the K-th (episodes 50+K..49+K+N): a recording of "
                        "placements another one does not hold")
    p.add_argument("--size", type=int, default=96, help="image side the model sees (the checkpoint declares it)")
    p.add_argument("--noise", type=float, default=0.1, help="std of the noise on the executed position delta")
    p.add_argument("--pushes", type=float, default=0.0, metavar="RATE",
                   help=f"push the executed action off the expert's path for {PUSH_STEPS[0]}-{PUSH_STEPS[1]} "
                        "steps, with this probability at each step of its travel (0.03: about one push in 33 steps); "
                        "the recorded action stays the expert's")
    p.add_argument("--seed", type=int, default=le.DEFAULT_SEED)
    p.add_argument("--videos", action="store_true", help="store the cameras as AV1 videos instead of PNG images")
    p.add_argument("--workers", type=int, default=1,
                   help="record in this many processes (one scene each), into OUT/shards/K, merged into OUT/lerobot")
    p.add_argument("--takeover-port", type=int, default=None, metavar="PORT",
                   help="the cofact-serve whose policy leads each episode before the expert takes over; only the "
                        "expert's frames from there are recorded")
    p.add_argument("--takeover-host", default="127.0.0.1")
    p.add_argument("--takeover-after", default="30-200", metavar="FIRST-LAST",
                   help="the policy's number of steps, drawn per episode (seeded) from this range")
    args = p.parse_args(argv)
    try:
        task_ids = parse_tasks(args.tasks, 10)
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: a number of processes, 1 or more")
        if not 0.0 <= args.pushes <= 1.0:
            raise ValueError(f"--pushes {args.pushes}: a probability a step, 0 to 1")
        if args.takeover_port is not None:
            from cofact_lab.libero_takeover import connect, parse_after

            args.takeover_after = parse_after(args.takeover_after)
            policy, args.takeover_checkpoint = connect(args.takeover_host, args.takeover_port)
            policy.close()  # asked for its checkpoint only: each recording process connects for itself
        episodes = episode_list(task_ids, episode_ids(args.init_states, args.sampled, args.sampled_from))
        t0 = time.perf_counter()
        if args.workers > 1 or (args.out / "shards").is_dir():
            out = record_in_workers(args.out, args, episodes, args.workers)
        else:
            out = record(args.out, args, episodes)
    except ValueError as exc:
        sys.exit(f"cofact-make-libero-dataset: {exc}")
    out["minutes"] = round((time.perf_counter() - t0) / 60, 1)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
