"""Argument handling shared by the cofact-client subcommands."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def cofact_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The CofactVLA parameters given on the command line (the server's defaults for the rest)."""
    return {k: getattr(args, k) for k in ("mode", "gamma", "beta") if getattr(args, k, None) is not None}


def connect_or_report(args: argparse.Namespace, prog: str):
    """A connected policy, or None after printing why the server could not be reached."""
    from cofact_client import PolicyError, connect

    try:
        return connect(args.host, args.port, args.transport, api_key=args.api_key, connect_timeout_s=args.wait_s)
    except PolicyError as exc:
        print(f"{prog}: cannot reach the policy server: {exc}", file=sys.stderr)
        return None
