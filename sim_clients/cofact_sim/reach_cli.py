"""`cofact-client reach`: closed-loop evaluation in the confounded reaching world through the server.
The whole client is ReachEnvironment (reach_env.py) on the shared simulator evaluation; this module
keeps the names scripts import."""

from __future__ import annotations

import argparse

from cofact_sim.reach_env import ReachEnvironment, request_seed, world_for

__all__ = ["add_arguments", "add_subcommand", "request_seed", "run", "world_for"]


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    return ReachEnvironment.add_subcommand(subparsers)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cofact_sim.evaluation import add_evaluation_arguments

    add_evaluation_arguments(p, ReachEnvironment)


def run(args: argparse.Namespace) -> int:
    from cofact_sim.evaluation import run as evaluate

    return evaluate(args, ReachEnvironment)
