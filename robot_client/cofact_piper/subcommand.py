"""The `cofact-client piper` entry point: one episode on the arm (piper_cli), and `piper trials` (trials_cli)."""

from __future__ import annotations

import argparse

from cofact_piper import piper_cli, trials_cli


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("piper", help="drive an AgileX PiPer with two RealSense cameras",
                              description=piper_cli.__doc__)
    piper_cli.add_arguments(p)
    p.set_defaults(run=piper_cli.run)
    trials_cli.add_trials_parser(p.add_subparsers(dest="piper_command", metavar="{trials}"))
    return p
