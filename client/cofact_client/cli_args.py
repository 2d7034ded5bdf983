"""Argument handling shared by the cofact-client subcommands: the flags every client takes (connection,
intervention parameters, chunking, output and resume, episode pools), connecting from them, reading the
server's metadata, and checking the parameters against it."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping
from typing import Any

from cofact_client.metadata import MetadataError, ServerMetadata
from cofact_client.vocabulary import INTERVENTIONS, PARAMETERS, PRESETS

SECRET_FLAGS = ("--api-key",)


# ------------------------------------------------------------------ the flags
def add_connection_arguments(p: argparse.ArgumentParser, wait_s: float = 60.0) -> None:
    from cofact_client.tls import add_tls_arguments

    p.add_argument("--host", default="127.0.0.1", help="policy server host")
    p.add_argument("--port", type=int, default=None, help="server port (default 8000 for ws, 50051 for grpc)")
    p.add_argument("--transport", default="ws", choices=["ws", "grpc"], help="websocket (openpi protocol) or gRPC")
    p.add_argument("--api-key", default=None, help="the server's api key, if it has one (never written to disk)")
    p.add_argument("--wait-s", type=float, default=wait_s, help="how long to wait for the server at start")
    add_tls_arguments(p)


def add_intervention_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", default=None, metavar="INTERVENTION",
                   help=f"the intervention ({', '.join(INTERVENTIONS)}); each pins its server mode, gamma and beta "
                   "(none: plain pi0.5, gamma 0 and beta 0; ccr: CCR alone at beta 0.15; opg, cfg, add, sub: "
                   "gamma 2 and beta 0; opg+ccr: gamma 2, beta 0.15). Without --mode: the server's defaults")
    p.add_argument("--gamma", type=float, default=None, help="guidance scale: replaces the --mode's (or the "
                   "server's default) as given")
    p.add_argument("--beta", type=float, default=None, help="CCR strength: replaces the --mode's (or the "
                   "server's default) as given; the records and reports name what was applied (--mode none "
                   "--beta 0.15 is ccr)")


def add_chunking_arguments(p: argparse.ArgumentParser, simulated_delay: bool = True) -> None:
    p.add_argument("--replan-steps", type=int, default=5, help="actions executed from each chunk (openpi: 5)")
    if simulated_delay:
        p.add_argument("--simulated-delay-steps", type=int, default=0, metavar="D",
                       help="simulate inference that takes D steps: the current chunk runs D more steps while the "
                       "next is computed, which then starts at its action D (chunks need replan + 2D actions)")
    p.add_argument("--rtc", action="store_true",
                   help="real-time chunking: each request carries the current chunk's actions not yet executed and "
                   "the delay, and the server denoises the new chunk to continue them (a smooth seam)")
    p.add_argument("--rtc-horizon", type=_horizon, default=None, metavar="H",
                   help="with --rtc: guide only the new chunk's first H actions toward the current chunk (at least "
                   "the delay; 'full': every action the two chunks share). Default: the replan steps for guided "
                   "requests (any mode but none, the server's default mode included: the full overlap costs them "
                   "success), the full overlap for mode none")


FULL_OVERLAP = 1 << 30  # --rtc-horizon full: longer than any chunk, so the horizon is the whole overlap


def _horizon(text: str) -> int:
    if text == "full":
        return FULL_OVERLAP
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of actions or 'full', got {text!r}") from None


def resolve_rtc_horizon(args: argparse.Namespace, meta: ServerMetadata | Mapping[str, Any],
                        cofact: dict[str, Any]) -> None:
    """With --rtc and no --rtc-horizon: the replan steps when the requests are guided (their mode, or else the
    server's default, is not none), else the full overlap. Measured on reach (README, real-time chunking): RTC
    after OPG over the whole overlap lost 27 points of success at D = 0, the replan steps kept it."""
    if not getattr(args, "rtc", False) or getattr(args, "rtc_horizon", None) is not None:
        return
    if applied_defaults(cofact, meta).get("mode") != "none":
        args.rtc_horizon = args.replan_steps


def add_output_arguments(p: argparse.ArgumentParser, default_out: str) -> None:
    p.add_argument("--out", default=default_out, help="episode log, summary.json and plot go here; a rerun with "
                   "the same settings resumes, one with other settings is refused")
    p.add_argument("--retry-errors", action="store_true", help="on resume, run again the episodes that ended "
                   "in an error (a failed policy call or environment)")


def add_pool_arguments(p: argparse.ArgumentParser, workers_help: str, episodes_help: str = "episodes per condition",
                       seed_help: str = "scene and request seed") -> None:
    p.add_argument("--episodes", type=int, default=50, help=episodes_help)
    p.add_argument("--workers", type=int, default=1, help=workers_help)
    p.add_argument("--seed", type=int, default=7, help=seed_help)
    p.add_argument("--ray", action="store_true", help="run episodes as Ray tasks (--workers: most in flight; "
                   "default: the cluster's CPUs)")
    p.add_argument("--ray-address", default=None, help='Ray cluster to join ("auto" for a running one); '
                   "default: start a local instance")


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """--help with each option's default, except where there is none to show (None, False, [])."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.default in (None, False, [], argparse.SUPPRESS) or "%(default)" in text
                or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)".strip()


# ------------------------------------------------------------------ connecting and the server's metadata
def connect_from_args(args: argparse.Namespace, **kwargs: Any):
    """A connected policy as the command line asks (raises PolicyError, or ValueError for a bad TLS flag)."""
    from cofact_client.connection_settings import connection_from_args

    return connection_from_args(args).connect(**kwargs)


def connect_or_report(args: argparse.Namespace, prog: str):
    """A connected policy, or None after printing why the server could not be reached."""
    from cofact_client.connection_settings import connection_from_args

    try:
        connection = connection_from_args(args)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
    return connection.connect_or_report(prog)


def metadata_or_report(policy, prog: str) -> ServerMetadata | None:
    """The server's typed metadata, or None after printing one line that says what it lacks."""
    try:
        return ServerMetadata.from_wire(policy.get_server_metadata())
    except MetadataError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None


def _wire(meta: ServerMetadata | Mapping[str, Any]) -> Mapping[str, Any]:
    return meta.to_wire() if isinstance(meta, ServerMetadata) else meta


# ------------------------------------------------------------------ the intervention parameters
def cofact_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The CofactVLA parameters the command line asks for: a --mode that names an intervention pins its server mode,
    gamma and beta, and --gamma/--beta, where given, replace them as given (what is on a command line is sent);
    without --mode, the server's defaults for what is not given. A --mode that is no intervention is sent as it is
    (and refused by params_or_report unless the server has such a mode)."""
    name = getattr(args, "mode", None)
    params: dict[str, Any] = dict(PRESETS[name]) if name in PRESETS else ({"mode": name} if name else {})
    params.update({k: getattr(args, k) for k in ("gamma", "beta") if getattr(args, k, None) is not None})
    return params


def check_params_against_metadata(cofact: dict[str, Any], meta: ServerMetadata | Mapping[str, Any]) -> str | None:
    """Why the server would refuse these CofactVLA parameters (None when it would take them), judged from
    its metadata before any episode runs: the mode must be one of its "modes", gamma and beta finite
    non-negative numbers, inside its "parameter_ranges" ({"gamma": [lo, hi], ...}) where it publishes them."""
    meta = _wire(meta)
    modes = meta.get("modes")
    if "mode" in cofact and modes is not None and cofact["mode"] not in modes:
        known = [n for n in INTERVENTIONS if PRESETS[n]["mode"] in modes]
        return f"--mode {cofact['mode']!r} is not a mode this server has; expected one of {', '.join(known)}"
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


def applied_defaults(cofact: dict[str, Any], meta: ServerMetadata | Mapping[str, Any]) -> dict[str, Any]:
    """The parameters the server will apply: the command line's, else the server's published defaults."""
    defaults = _wire(meta).get("defaults") or {}
    return {k: cofact.get(k, defaults.get(k)) for k in PARAMETERS}


def params_or_report(args: argparse.Namespace, meta: ServerMetadata | Mapping[str, Any],
                     prog: str) -> dict[str, Any] | None:
    """The command line's CofactVLA parameters when the server's metadata says it takes them; otherwise
    None after printing one line that says why (the caller exits 2 before running any episode)."""
    cofact = cofact_overrides(args)
    problem = check_params_against_metadata(cofact, meta)
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return None
    return cofact


def chunking_problem(args: argparse.Namespace, meta: ServerMetadata) -> str | None:
    """Why --replan-steps/--simulated-delay-steps do not fit the server's chunks (None when they do)."""
    k, d = args.replan_steps, getattr(args, "simulated_delay_steps", 0)
    if k < 1 or d < 0:
        return f"--replan-steps {k} must be >= 1 and --simulated-delay-steps {d} >= 0"
    h = getattr(args, "rtc_horizon", None)
    if h is not None and (h < 1 or not getattr(args, "rtc", False)):
        return f"--rtc-horizon {h} needs --rtc and must be >= 1"
    if d and k + 2 * d > meta.chunk_size:
        return (f"--replan-steps {k} with --simulated-delay-steps {d} needs chunks of {k + 2 * d} actions; this "
                f"server's have {meta.chunk_size}")
    return None


# ------------------------------------------------------------------ what is written to disk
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
