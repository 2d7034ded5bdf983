"""An evaluation's settings, parsed once from the command line into frozen dataclasses: the connection, the
intervention parameters, the chunking, the episode pool, the output and the simulator's own options. Everything
below the command (the pools, the workers, the episodes, the simulator's hooks) reads these, never the parsed
flags; all of it pickles, so spawned processes and Ray tasks get the same settings."""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cofact_client.connection_settings import Connection, connection_from_args


@dataclass(frozen=True)
class Chunking:
    replan_steps: int = 5
    delay_steps: int = 0  # --simulated-delay-steps
    rtc: bool = False
    rtc_horizon: int | None = None


@dataclass(frozen=True)
class Evaluation:
    options: Any  # the simulator's own, its `Options` dataclass
    connection: Connection = Connection()
    cofact: tuple[tuple[str, Any], ...] = ()  # the parameters each request asks for (mode, gamma, beta)
    chunking: Chunking = Chunking()
    episodes: int = 50
    workers: int = 1
    seed: int = 7
    ray: bool = False
    ray_address: str | None = None
    out: Path = Path("out/sim")
    retry_errors: bool = False

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.cofact)


def options_from_args(options_type: type, args: argparse.Namespace) -> Any:
    """A simulator's options: each field from the flag of the same name (lists frozen as tuples)."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(options_type)}
    return options_type(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def from_args(args: argparse.Namespace, options_type: type) -> Evaluation:
    """The evaluation the parsed command line describes (ValueError names a bad TLS flag)."""
    from cofact_client.cli_args import cofact_overrides

    connection = connection_from_args(args)
    chunking = Chunking(args.replan_steps, args.simulated_delay_steps, args.rtc, args.rtc_horizon)
    return Evaluation(options_from_args(options_type, args), connection, tuple(cofact_overrides(args).items()),
                      chunking, args.episodes, args.workers, args.seed, args.ray, args.ray_address, Path(args.out),
                      args.retry_errors)
