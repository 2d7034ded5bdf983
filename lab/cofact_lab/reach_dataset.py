"""Scripted-expert demonstrations of the reaching world, written as a lerobot `LeRobotDataset` on
local disk (no hub), so lerobot's own tools and `lerobot-train` read it.

`cofact-make-reach-dataset --out DIR --episodes 500 --confounder size --confounder-rate 0.9`
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cofact_sim.reach_world import (
    ACTION_SPACES,
    CONFOUNDERS,
    LAYOUTS,
    WorldConfig,
    expert_chunk,
    render,
    sample_scene,
    step,
)

FPS = 10
FORMAT = 3  # 2: state/action statistics over all frames; 3: noise-injected rollouts


def features(cfg: WorldConfig) -> dict:
    s = cfg.image_size
    return {
        "observation.image": {"dtype": "image", "shape": (s, s, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,),
                   "names": ["x", "y"] if cfg.action_space == "position" else ["dx", "dy"]},
    }


def write_reach_dataset(root: str | Path, episodes: int, cfg: WorldConfig, seed: int = 0,
                        repo_id: str = "local/cofact_reach", progress: bool = True, frames_per_episode: int = 12,
                        wander: float = 1.0):
    """`episodes` training scenes of `frames_per_episode` frames, each labelled with the expert's action.

    With probability `wander` a step executes a random move instead of the label (noise injection as in
    DART; at 1.0 the states come from a random walk and the expert only labels them, as in DAgger):
    had the expert driven, the gripper would lie on the straight path to the target in every frame, and
    its position alone (in the state and in the image) would tell a policy where the target is.
    Returns the finalised LeRobotDataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    root = Path(root)
    dataset = LeRobotDataset.create(repo_id=repo_id, root=root, fps=FPS, features=features(cfg), use_videos=False)
    rng = np.random.default_rng(seed)
    dominant_named = 0
    columns: dict[str, list[np.ndarray]] = {"observation.state": [], "action": []}
    for _ in tqdm(range(episodes), desc="episodes", unit="ep", disable=not progress):
        scene = sample_scene(cfg, "train", rng)
        dominant_named += scene.target == scene.dominant
        for _ in range(frames_per_episode):
            action = expert_chunk(scene, cfg, rng)[0]
            frame = {"observation.state": scene.gripper.astype(np.float32), "action": action.astype(np.float32)}
            for key, value in frame.items():
                columns[key].append(value)
            dataset.add_frame({"observation.image": render(scene, cfg), **frame, "task": scene.instruction})
            step(scene, action if rng.random() >= wander else _random_action(scene, cfg, rng), cfg)
        dataset.save_episode()
    dataset.finalize()
    _write_global_stats(root, {k: np.stack(v) for k, v in columns.items()})
    (root / "cofact_world.json").write_text(json.dumps({"format": FORMAT, "world": asdict(cfg), "seed": seed,
                                                        "episodes": episodes,
                                                        "dominant_named_rate": dominant_named / episodes}, indent=2))
    return dataset


def _random_action(scene, cfg: WorldConfig, rng: np.random.Generator) -> np.ndarray:
    if cfg.action_space == "position":
        return rng.uniform(0.0, 1.0, 2)
    angle = rng.uniform(0, 2 * np.pi)
    return cfg.max_step * np.array([np.cos(angle), np.sin(angle)])


def _write_global_stats(root: Path, columns: dict[str, np.ndarray]) -> None:
    """Replace the state/action statistics by ones over all frames.

    lerobot aggregates per-episode statistics, and its aggregated quantiles are averages of per-episode
    quantiles: for an episode whose action is nearly constant (a reach target) those collapse to a
    narrow band, and pi0.5's quantile normalisation would blow actions up a hundredfold.
    """
    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    for key, x in columns.items():
        entry = stats[key]
        entry.update(min=x.min(0).tolist(), max=x.max(0).tolist(), mean=x.mean(0).tolist(), std=x.std(0).tolist())
        for q in [k for k in entry if k.startswith("q") and k[1:].isdigit()]:
            entry[q] = np.quantile(x, int(q[1:]) / 100, axis=0).tolist()
    path.write_text(json.dumps(stats, indent=4))


def add_world_arguments(p: argparse.ArgumentParser, n_objects: int, n_colours: int, layout: str,
                        confounder_rate: float) -> None:
    """The world's command-line settings (shared with cofact-train-reach, which has its own defaults)."""
    p.add_argument("--confounder", default="size", choices=CONFOUNDERS)
    p.add_argument("--confounder-rate", type=float, default=confounder_rate,
                   help="P(the named target is the dominant object) in the demonstrations; 0: a control")
    p.add_argument("--salience", type=float, default=0.8)
    p.add_argument("--n-objects", type=int, default=n_objects)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--n-colours", type=int, default=n_colours, help="colours drawn from (the first n)")
    p.add_argument("--layout", default=layout, choices=LAYOUTS, help="slots: the four quadrant centres")
    p.add_argument("--action-space", default="position", choices=ACTION_SPACES,
                   help="position: where the gripper should go; delta: its move")
    p.add_argument("--colour-and-shape", action="store_true")


def world_from_args(args: argparse.Namespace) -> WorldConfig:
    return WorldConfig(n_objects=args.n_objects, colour_only=not args.colour_and_shape, image_size=args.image_size,
                       action_space=args.action_space, n_colours=args.n_colours, layout=args.layout,
                       confounder=args.confounder, salience=args.salience, confounder_rate=args.confounder_rate)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="dataset root (must not exist yet)")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    add_world_arguments(p, n_objects=3, n_colours=6, layout="free", confounder_rate=0.9)
    args = p.parse_args(argv)
    cfg = world_from_args(args)
    ds = write_reach_dataset(args.out, args.episodes, cfg, args.seed)
    print(f"wrote {ds.num_episodes} episodes, {ds.num_frames} frames to {args.out}")


if __name__ == "__main__":
    main()
