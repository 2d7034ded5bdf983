"""`cofact-client`: the client-side commands. Each subcommand is an entry point in the
"cofact_client.subcommands" group naming a function that adds its subparser (and sets `run`); only
the subcommand being run is loaded, so this module imports no simulator and no robot SDK."""

from __future__ import annotations

import argparse
import logging
import sys
from importlib.metadata import EntryPoint, entry_points

GROUP = "cofact_client.subcommands"


def subcommands() -> dict[str, EntryPoint]:
    """Every installed subcommand by name (a package adds one with an entry point in GROUP)."""
    return {ep.name: ep for ep in sorted(entry_points(group=GROUP), key=lambda ep: ep.name)}


def requested_command(argv: list[str]) -> str | None:
    """The subcommand named on the command line, found without loading any of them."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--log-level")
    pre.add_argument("command", nargs="?")
    known, _ = pre.parse_known_args(argv)
    return known.command


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser for this command line: the requested subcommand in full, the others by name only."""
    parser = argparse.ArgumentParser(prog="cofact-client", description=__doc__)
    parser.add_argument("--log-level", default="WARNING")
    # a subcommand that hands another tool's flags to that tool's parser names their prefix (lerobot's "--robot.")
    parser.set_defaults(forwarded_prefix=None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    wanted = requested_command(argv)
    for name, ep in subcommands().items():
        if name == wanted:
            ep.load()(sub)
        else:  # a placeholder: its own --help loads it
            sub.add_parser(name, help=f"see `cofact-client {name} --help` ({ep.value.split(':')[0]})")
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args, rest = parser.parse_known_args(argv)
    if rest and not (args.forwarded_prefix and rest[0].startswith(args.forwarded_prefix)):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.forwarded = rest  # the subcommand checks each (its own tool's parser does)
    logging.basicConfig(level=args.log_level.upper())
    sys.exit(args.run(args))


if __name__ == "__main__":
    main()
