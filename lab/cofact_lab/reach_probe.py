"""The word-swap probe: does a reach checkpoint use the instruction at all?

On conflict scenes, each sample's chunk is predicted twice with the same noise seed: once for the scene's
own instruction, and once with its colour word swapped for the dominant object's. The share of samples
whose chosen object (the one nearest where the chunk ends) changes with the word is the probe. Before a
model binds words to objects it looks exactly like one that never receives the language (the probe is
then ~0), whatever its loss; a model that follows the words scores near 1.

    python -m cofact_lab.reach_probe runs/base/checkpoint            # one checkpoint
    python -m cofact_lab.reach_probe --train-dir runs/base/train     # every checkpoint lerobot-train saved
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# A checkpoint whose probe is below this does not use language reliably enough to be a control.
PROBE_BAR = 0.8
PROBE_SCENES, PROBE_SEEDS, PROBE_SEED = 50, 4, 1234


@dataclass
class ProbeResult:
    swap_changes_pick: float  # share of samples whose chosen object changes with the colour word
    follows_instruction: float  # share whose chosen object is the named one (own instruction)
    follows_swapped: float  # share whose chosen object is the newly named one (swapped instruction)
    samples: int

    def line(self) -> str:
        return (f"word swap changes the pick {100 * self.swap_changes_pick:.1f}% "
                f"(picks the named object {100 * self.follows_instruction:.1f}%, "
                f"the swapped-in one {100 * self.follows_swapped:.1f}%; {self.samples} samples)")


def swapped_instruction(scene) -> str:
    """The scene's instruction with the target's colour word replaced by the dominant object's."""
    target, dominant = scene.target_object.colour, scene.objects[scene.dominant].colour
    swapped = re.sub(rf"\b{re.escape(target)}\b", dominant, scene.instruction)
    if swapped == scene.instruction:
        raise ValueError(f"instruction {scene.instruction!r} does not name the target by its colour {target!r}")
    return swapped


def chosen_object(scene, chunk: np.ndarray, world) -> int:
    """The object nearest to where the chunk would leave the gripper."""
    chunk = np.asarray(chunk, dtype=np.float64)[:, :2]
    end = chunk[-1] if world.action_space == "position" else scene.gripper + chunk.sum(0)
    return int(np.argmin([np.linalg.norm(end - o.position) for o in scene.objects]))


def observation(scene, world, engine, instruction: str) -> dict[str, Any]:
    """A feature-keyed observation for CofactPI05.predict (the top-down image on every camera)."""
    from lerobot.utils.constants import OBS_STATE

    from cofact_sim.reach_world import render

    state = np.zeros(engine.state_dim, np.float32)
    state[:2] = scene.gripper
    image = render(scene, world)
    return {**{key: image for key in engine.image_keys}, OBS_STATE: state, "task": instruction}


def word_swap_probe(engine, world, scenes: int = PROBE_SCENES, seeds: int = PROBE_SEEDS, seed: int = PROBE_SEED,
                    batch: int = 50) -> ProbeResult:
    """The probe on `scenes` conflict scenes x `seeds` noise seeds, plain pi0.5 (no intervention)."""
    from cofact_server.model.params import PLAIN
    from cofact_sim.reach_world import sample_scene

    rng = np.random.default_rng(seed)
    samples = [(sample_scene(world, "conflict", rng), s) for _ in range(scenes) for s in range(seeds)]
    changed = follows = follows_swapped = 0
    for start in range(0, len(samples), batch):
        part = samples[start:start + batch]
        obs = [observation(sc, world, engine, sc.instruction) for sc, _ in part]
        obs += [observation(sc, world, engine, swapped_instruction(sc)) for sc, _ in part]
        params = [PLAIN.updated({"seed": seed * 1000 + i}) for i in range(start, start + len(part))] * 2
        chunks = engine.predict(obs, params)
        for j, (scene, _) in enumerate(part):
            own, swapped = chosen_object(scene, chunks[j], world), chosen_object(scene, chunks[len(part) + j], world)
            changed += own != swapped
            follows += own == scene.target
            follows_swapped += swapped == scene.dominant
    n = len(samples)
    return ProbeResult(changed / n, follows / n, follows_swapped / n, n)


def probe_checkpoint(path: str | Path, world=None, threads: int | None = 1, **kwargs) -> ProbeResult:
    """Load a checkpoint (the bundled names too) on the CPU and probe it in its training world."""
    import torch

    from cofact_server.model.checkpoints.loading import load_policy, resolve_checkpoint, training_record
    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_sim.reach_world import WorldConfig, world_settings

    if threads:
        torch.set_num_threads(threads)
    if world is None:
        record = training_record(resolve_checkpoint(path)) or {}
        world = WorldConfig(**world_settings(record.get("world")))
    return word_swap_probe(CofactPI05(load_policy(path, device="cpu")), world, **kwargs)


def saved_checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    """(step, pretrained_model dir) of every complete checkpoint lerobot-train has saved, by step."""
    found = []
    for d in (Path(train_dir) / "checkpoints").glob("[0-9]*"):
        # lerobot writes the training state after every file of pretrained_model/
        if (d / "training_state").is_dir() and (d / "pretrained_model" / "model.safetensors").is_file():
            found.append((int(d.name), d / "pretrained_model"))
    return sorted(found)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", nargs="*",
                   help="checkpoint directories or bundled names (reach, reach-plain, reach-control)")
    p.add_argument("--train-dir", type=Path, default=None,
                   help="probe every checkpoint lerobot-train saved there (world from RUN/dataset)")
    p.add_argument("--scenes", type=int, default=PROBE_SCENES)
    p.add_argument("--seeds", type=int, default=PROBE_SEEDS)
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = p.parse_args(argv)
    targets: list[tuple[str, Any]] = [(str(c), None) for c in args.ckpt]
    world = None
    if args.train_dir:
        from cofact_sim.reach_world import WorldConfig, world_settings

        meta = json.loads((args.train_dir.parent / "dataset" / "cofact_world.json").read_text())
        world = WorldConfig(**world_settings(meta["world"]))
        targets += [(f"step {step}", path) for step, path in saved_checkpoints(args.train_dir)]
    if not targets:
        p.error("name a checkpoint or --train-dir")
    results = {}
    for name, path in targets:
        r = probe_checkpoint(path or name, world if path else None, scenes=args.scenes, seeds=args.seeds)
        results[name] = vars(r)
        flag = "" if r.swap_changes_pick >= PROBE_BAR else f"  BELOW THE {PROBE_BAR:.0%} BAR"
        print(f"{name}: {r.line()}{flag}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
