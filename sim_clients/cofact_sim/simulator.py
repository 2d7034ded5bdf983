"""What a simulator client is: an Environment class that also says, as class methods, which flags it
takes and which episodes an evaluation runs. With that, `SimulatorEnvironment.add_subcommand` is its
whole `cofact-client` subcommand (connection, parameters, resumable log, workers or Ray, summary):

    [project.entry-points."cofact_client.subcommands"]
    reach = "cofact_sim.reach_env:ReachEnvironment.add_subcommand"
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass
from typing import Any, ClassVar

from cofact_client.metadata import ServerMetadata
from cofact_client.runtime import Environment


@dataclass(frozen=True)
class EpisodeSpec:
    condition: str  # a split, a perturbation, a variant: the summary's rows
    task_id: int
    episode: int


class SimulatorEnvironment(Environment):
    name: ClassVar[str]  # the subcommand, and the records' "suite"
    help: ClassVar[str] = ""
    default_out: ClassVar[str] = "out/sim"
    smoothness_dims: ClassVar[int | None] = None  # the leading action dims the seams and jerk are measured on
    jerk_order: ClassVar[int] = 2  # actions are velocities: jerk is their second difference

    def __init__(self, setup: Any, spec: EpisodeSpec, meta: ServerMetadata, seed: int):
        """One episode's environment. `setup` is what prepare() made, shared by every episode (picklable)."""
        self.setup, self.spec, self.meta, self.seed = setup, spec, meta, seed

    # ---------------------------------------------------------------- the class's description of a run
    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        """Flags of this simulator beyond the shared ones (connection, parameters, chunking, output, pool)."""

    @classmethod
    def prepare(cls, args: argparse.Namespace, meta: ServerMetadata) -> Any:
        """What every episode shares (a world, a suite); a ValueError names a flag that does not fit (exit 2)."""
        return None

    @classmethod
    def settings(cls, setup: Any) -> dict[str, Any]:
        """What decides the results besides the checkpoint, parameters, chunking and seed (a resume must match)."""
        return {}

    @classmethod
    def episodes(cls, args: argparse.Namespace, setup: Any) -> list[EpisodeSpec]:
        raise NotImplementedError

    @classmethod
    def title(cls, setup: Any) -> str:
        """The summary's title and the records' "task"."""
        return cls.name

    @classmethod
    def add_subcommand(cls, subparsers) -> argparse.ArgumentParser:
        """The entry point: adds `cofact-client <name>` for this environment."""
        from cofact_sim.evaluation import add_evaluation_arguments, run

        p = subparsers.add_parser(cls.name, help=cls.help, description=cls.help)
        add_evaluation_arguments(p, cls)
        p.set_defaults(run=functools.partial(run, cls=cls))
        return p

    # ---------------------------------------------------------------- one episode
    @property
    def max_steps(self) -> int:
        raise NotImplementedError

    @property
    def prompt(self) -> str:
        """The instruction this episode sends."""
        raise NotImplementedError

    def request_kwargs(self, step: int) -> dict[str, Any]:
        """More for the request made at `step` (a noise seed, so episodes pair across interventions)."""
        return {}
