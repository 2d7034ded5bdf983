"""The confounded reaching world as a simulator client: one ReachEnvironment per episode, observed as
the server's metadata says (the top-down image on every image key, resized with padding to the
checkpoint's resolution; the gripper position, zero-padded, as the state). The first two action
dimensions are the gripper's move. Episodes run to the step limit; success is judged at the end.
Splits are the summary's conditions."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cofact_client.metadata import ServerMetadata
from cofact_sim import evaluation
from cofact_sim import reach_world as rw
from cofact_sim.evaluation_settings import Evaluation
from cofact_sim.simulator import EpisodeSpec, SimulatorEnvironment, noise_seed


@dataclass(frozen=True)
class ReachOptions:
    """`cofact-client reach`'s own flags; each world setting left None is the checkpoint's training world's."""

    split: tuple[str, ...] | None = None
    n_objects: int | None = None
    confounder: str | None = None
    salience: float | None = None
    image_size: int | None = None
    action_space: str | None = None
    n_colours: int | None = None
    layout: str | None = None
    colour_and_shape: bool | None = None


def world_for(meta: dict[str, Any], options: ReachOptions) -> rw.WorldConfig:
    """The checkpoint's training world (from the server's metadata) with the command line's overrides."""
    settings = rw.world_settings((meta.get("trained_on") or {}).get("world"))
    flags = {"n_objects": options.n_objects, "confounder": options.confounder, "salience": options.salience,
             "image_size": options.image_size, "action_space": options.action_space, "n_colours": options.n_colours,
             "layout": options.layout,
             "colour_only": None if options.colour_and_shape is None else not options.colour_and_shape}
    settings.update({k: v for k, v in flags.items() if v is not None})
    return rw.WorldConfig(**settings)


def request_seed(seed: int, split: str, episode: int, step: int) -> int:
    """The noise seed of one request, from the episode and step alone: every intervention evaluated on an
    episode meets the same scene and the same noise at the same step, so their differences are paired."""
    # + 1: the noise seeds were first numbered by the split's place among all splits (train first); kept so every
    # recorded figure reruns with the same noise
    number = rw.eval_split_number(split) + 1
    return noise_seed(seed, number, episode, step)


class ReachEnvironment(SimulatorEnvironment):
    name = "reach"
    help = "evaluate in the confounded 2-D reaching world"
    default_out = "out/reach"
    smoothness_dims = 2  # the gripper's move per step (a velocity); the rest is padding
    Options = ReachOptions

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        p.add_argument("--split", action="append", default=None, choices=list(rw.EVAL_SPLITS),
                       help="evaluation split (repeatable; default: conflict)")
        # The world: by default the one the checkpoint was trained on (its metadata's "trained_on"), else
        # WorldConfig's defaults; each flag overrides one setting.
        p.add_argument("--n-objects", type=int, default=None)
        p.add_argument("--confounder", default=None, choices=rw.CONFOUNDERS)
        p.add_argument("--salience", type=float, default=None)
        p.add_argument("--image-size", type=int, default=None)
        p.add_argument("--action-space", default=None, choices=rw.ACTION_SPACES)
        p.add_argument("--n-colours", type=int, default=None)
        p.add_argument("--layout", default=None, choices=rw.LAYOUTS)
        p.add_argument("--colour-and-shape", action="store_true", default=None,
                       help='instructions like "move to the red square"')

    @classmethod
    def prepare(cls, evaluation: Evaluation, meta: ServerMetadata) -> rw.WorldConfig:
        return world_for({"trained_on": meta.trained_on}, evaluation.options)

    @classmethod
    def settings(cls, world: rw.WorldConfig) -> dict[str, Any]:
        return {"world": asdict(world)}

    @classmethod
    def episodes(cls, evaluation: Evaluation, world: rw.WorldConfig) -> list[EpisodeSpec]:
        return [EpisodeSpec(split, 0, e) for split in evaluation.options.split or ["conflict"]
                for e in range(evaluation.episodes)]

    @classmethod
    def title(cls, world: rw.WorldConfig) -> str:
        return f"reach ({world.confounder} confounder)"

    def __init__(self, world: rw.WorldConfig, spec: EpisodeSpec, meta: ServerMetadata, seed: int):
        super().__init__(world, spec, meta, seed)
        self.world = world
        self.reset()

    def reset(self) -> None:
        self.executed: list[list[float]] = []  # the 2-D actions applied, for the out-of-distribution figures
        rng = np.random.default_rng([self.seed, rw.eval_split_number(self.spec.condition), self.spec.episode])
        self.scene = rw.sample_scene(self.world, self.spec.condition, rng)

    @property
    def max_steps(self) -> int:
        return self.world.max_steps

    @property
    def prompt(self) -> str:
        return self.scene.instruction

    def request_kwargs(self, step: int) -> dict[str, Any]:
        return {"seed": request_seed(self.seed, self.spec.condition, self.spec.episode, step)}

    def observation(self) -> dict[str, Any]:
        from cofact_client.image_tools import resize_with_pad

        size = int(self.meta.image_resolution[0])
        image = resize_with_pad(rw.render(self.scene, self.world), size, size)
        state = np.zeros(self.meta.state_dim, np.float32)
        state[:2] = self.scene.gripper
        return {**{k: image for k in self.meta.image_keys}, self.meta.state_key: state,
                self.meta.prompt_key: self.scene.instruction}

    def apply_action(self, action: np.ndarray | None) -> None:
        if action is not None:
            self.executed.append([round(float(a), 4) for a in np.asarray(action, dtype=np.float64)[:2]])
        rw.step(self.scene, action, self.world)

    def done(self) -> bool:
        return self.scene.steps >= self.world.max_steps

    def success(self) -> bool:
        return rw.success(self.scene, self.world)

    def record(self) -> dict[str, Any]:
        scene, world = self.scene, self.world
        return {"target_is_dominant": scene.target == scene.dominant,
                "final_distance": float(np.linalg.norm(scene.gripper - scene.target_object.position)),
                "ended_on_dominant": bool(np.linalg.norm(scene.gripper - scene.objects[scene.dominant].position)
                                          <= world.success_radius),
                # ending farther than the success radius from every object: on neither the named one nor another
                "nearest_object_distance": float(min(np.linalg.norm(scene.gripper - o.position)
                                                     for o in scene.objects)),
                "executed_actions": self.executed}


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """The `cofact-client reach` entry point."""
    return evaluation.add_subcommand(subparsers, ReachEnvironment)
