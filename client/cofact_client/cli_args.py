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
    from cofact_client.tls import tls_from_args

    try:
        tls = tls_from_args(args)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    try:
        return connect(args.host, args.port, args.transport, api_key=args.api_key, connect_timeout_s=args.wait_s,
                       tls=tls)
    except PolicyError as exc:
        print(f"{prog}: cannot reach the policy server: {exc}", file=sys.stderr)
        return None


PARAMETERS = ("mode", "gamma", "beta")


def check_params_against_metadata(cofact: dict[str, Any], meta: dict[str, Any]) -> str | None:
    """Why the server would refuse these CofactVLA parameters (None when it would take them), judged from
    its metadata before any episode runs: the mode must be one of its "modes", gamma and beta finite
    non-negative numbers, inside its "parameter_ranges" ({"gamma": [lo, hi], ...}) where it publishes them."""
    import math

    modes = meta.get("modes")
    if "mode" in cofact and modes is not None and cofact["mode"] not in modes:
        return f"--mode {cofact['mode']!r} is not a mode this server has; expected one of {', '.join(modes)}"
    ranges = meta.get("parameter_ranges") or {}
    for name in ("gamma", "beta"):
        if name not in cofact:
            continue
        value = cofact[name]
        if not math.isfinite(value) or value < 0:
            return f"--{name} {value}: expected a finite number >= 0"
        if name in ranges and not ranges[name][0] <= value <= ranges[name][1]:
            return f"--{name} {value} is outside this server's range [{ranges[name][0]}, {ranges[name][1]}]"
    return None


def applied_defaults(cofact: dict[str, Any], meta: dict[str, Any]) -> dict[str, Any]:
    """The parameters the server will apply: the command line's, else the server's published defaults."""
    defaults = meta.get("defaults") or {}
    return {k: cofact.get(k, defaults.get(k)) for k in PARAMETERS}


def params_or_report(args: argparse.Namespace, meta: dict[str, Any], prog: str) -> dict[str, Any] | None:
    """The command line's CofactVLA parameters when the server's metadata says it takes them; otherwise
    None after printing one line that says why (the caller exits 2 before running any episode)."""
    cofact = cofact_overrides(args)
    problem = check_params_against_metadata(cofact, meta)
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return None
    return cofact


SECRET_FLAGS = ("--api-key",)


def recordable_run(args: argparse.Namespace, argv: list[str]) -> dict[str, Any]:
    """The command line as it may be written to disk (run.json): secrets are left out of both the
    parsed options and the argv."""
    config = {k: v for k, v in vars(args).items() if k.replace("_", "-") not in {f[2:] for f in SECRET_FLAGS}
              and not callable(v)}
    clean: list[str] = []
    hide_next = False
    for token in argv:
        if hide_next:
            clean.append("***")
            hide_next = False
        elif token in SECRET_FLAGS:
            clean.append(token)
            hide_next = True
        elif token.split("=", 1)[0] in SECRET_FLAGS:
            clean.append(token.split("=", 1)[0] + "=***")
        else:
            clean.append(token)
    return {"argv": clean, "config": config}


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """--help with each option's default, except where there is none to show (None, False, [])."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default in (None, False, [], argparse.SUPPRESS) or "%(default)" in text
                or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)".strip()
