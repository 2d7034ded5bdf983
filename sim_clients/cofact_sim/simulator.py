"""What a simulator client is: an Environment class that also says, as class methods, which flags it
takes (and, in its `Options` dataclass, their typed values) and which episodes an evaluation runs. With
that, `cofact_sim.evaluation.add_subcommand(subparsers, TheEnvironment)` is its whole `cofact-client`
subcommand (connection, parameters, resumable log, run.json, threads, processes or Ray, progress,
summary), named by one entry point:

    [project.entry-points."cofact_client.subcommands"]
    reach = "cofact_sim.reach_env:add_subcommand"
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from cofact_client.metadata import ServerMetadata
from cofact_client.runtime import Environment
from cofact_sim.evaluation_settings import Evaluation


def noise_seed(*entropy: int) -> int:
    """One request's flow-matching noise seed from the numbers that name it (the run's seed, the episode's own
    numbers, the step): the same numbers give the same noise in every run, intervention and worker."""
    return int(np.random.SeedSequence(list(entropy)).generate_state(1)[0])


@dataclass(frozen=True)
class EpisodeSpec:
    condition: str  # a split, a perturbation, a variant: the summary's rows
    task_id: int
    episode: int


@dataclass(frozen=True)
class NoOptions:
    """A simulator without flags of its own."""


class SimulatorEnvironment(Environment):
    name: ClassVar[str]  # the subcommand, and the records' "suite"
    # the simulator's own flags as typed values: each field is read from the flag of the same name (add_arguments)
    Options: ClassVar[type] = NoOptions
    help: ClassVar[str] = ""
    default_out: ClassVar[str] = "out/sim"
    smoothness_dims: ClassVar[int | None] = None  # the leading action dims the seams and jerk are measured on
    jerk_order: ClassVar[int] = 2  # actions are velocities: jerk is their second difference
    # "threads" share one process; "processes" (spawned) for simulators whose rendering cannot share one
    # (MuJoCo's GL contexts); --ray runs either as Ray tasks
    pool: ClassVar[str] = "threads"
    workers_help: ClassVar[str] = "concurrent episodes, each its own connection"
    episodes_help: ClassVar[str] = "episodes per condition"
    seed_help: ClassVar[str] = "scene and request seed"

    def __init__(self, setup: Any, spec: EpisodeSpec, meta: ServerMetadata, seed: int):
        """One episode's environment. `setup` is what prepare() made, shared by every episode (picklable)."""
        self.setup, self.spec, self.meta, self.seed = setup, spec, meta, seed

    # ---------------------------------------------------------------- the class's description of a run
    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        """Flags of this simulator beyond the shared ones (connection, parameters, chunking, output, pool)."""

    @classmethod
    def check(cls, evaluation: Evaluation) -> None:
        """Flags judged before the server is reached; a ValueError names the one that does not fit (exit 2)."""

    @classmethod
    def prepare(cls, evaluation: Evaluation, meta: ServerMetadata) -> Any:
        """What every episode shares (a world, a suite); a ValueError names a flag that does not fit (exit 2)."""
        return None

    @classmethod
    def settings(cls, setup: Any) -> dict[str, Any]:
        """What decides the results besides the checkpoint, parameters, chunking and seed (a resume must match)."""
        return {}

    @classmethod
    def episodes(cls, evaluation: Evaluation, setup: Any) -> list[EpisodeSpec]:
        raise NotImplementedError

    @classmethod
    def title(cls, setup: Any) -> str:
        """The summary's title and the records' "task"."""
        return cls.name

    @classmethod
    def report(cls, setup: Any, out: Any, records: list[dict[str, Any]], summary: dict[str, Any]) -> str | None:
        """A simulator's own view of the results after the summary (added to `summary`, written to `out`);
        returns the text to print, or None."""
        return None

    @classmethod
    def describe(cls, setup: Any, spec: EpisodeSpec) -> dict[str, Any]:
        """The fields that say which episode a record is, error records included (the suite, the task)."""
        return {"suite": cls.name, "task": cls.title(setup)}

    @classmethod
    def open_worker(cls, setup: Any, evaluation: Evaluation) -> Any:
        """What one worker (a thread, a process, a Ray task) keeps across its episodes, such as a scene to
        reuse; made in that worker before its first episode."""
        return None

    @classmethod
    def close_worker(cls, state: Any) -> None:
        """Release what open_worker made."""

    @classmethod
    def create(cls, setup: Any, spec: EpisodeSpec, meta: ServerMetadata, evaluation: Evaluation,
               state: Any) -> SimulatorEnvironment:
        """One episode's environment, in the worker that runs it (`state`: what open_worker made there)."""
        return cls(setup, spec, meta, evaluation.seed)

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

    def finish(self, record: dict[str, Any]) -> None:
        """After the episode, with its record complete (a video written, its path added)."""
