"""`cofact-client`: the client-side commands. Each subcommand imports its heavy dependencies
(robosuite, the robot SDKs) only when it runs."""

from __future__ import annotations

import argparse
import logging
import sys

from cofact_client.tls import add_tls_arguments


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cofact-client", description=__doc__)
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    libero = sub.add_parser("libero", help="evaluate on LIBERO (robosuite, headless)")
    from cofact_sim import libero_cli  # argument definitions only; the simulator loads in run()

    libero_cli.add_arguments(libero)
    reach = sub.add_parser("reach", help="evaluate in the confounded 2-D reaching world")
    from cofact_sim import reach_cli

    reach_cli.add_arguments(reach)
    piper = sub.add_parser("piper", help="drive an AgileX PiPer with two RealSense cameras")
    from cofact_piper import piper_cli

    piper_cli.add_arguments(piper)
    for subcommand in (libero, reach, piper):  # every subcommand reaches the server the same way
        add_tls_arguments(subcommand)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper())
    if args.command == "libero":
        sys.exit(libero_cli.run(args))
    if args.command == "reach":
        sys.exit(reach_cli.run(args))
    if args.command == "piper":
        sys.exit(piper_cli.run(args))


if __name__ == "__main__":
    main()
