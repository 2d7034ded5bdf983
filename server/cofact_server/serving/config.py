"""ServeConfig: the one description of cofact-serve's settings. Its fields (with their help,
choices and parsers) are the command line: `cli.py` generates the flags from them, so a setting
is added here and nowhere else."""

from __future__ import annotations

import argparse
import dataclasses
import os
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cofact_client.vocabulary import DEFAULT_BETA, DEFAULT_GAMMA, DEFAULT_MODE, PARAMETER_RANGES
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.method.ccr import EPS_MODES, PLACEMENTS, SOLVERS
from cofact_server.model.method.guidance import GUIDANCE_MODES
from cofact_server.model.params import CofactParams

API_KEY_ENV = "COFACT_API_KEY"
CKPT_ENV = "COFACT_CKPT"


def setting(default: Any, help: str, *, parse: Callable[[str], Any] | None = None, choices=None,
            env: str | None = None, flag: str | None = None) -> Any:
    """A config field that is also a command-line flag (`flag`: its name when not --<field-name>)."""
    meta = {"help": help, "parse": parse, "choices": choices, "env": env, "flag": flag}
    if isinstance(default, (dict, list, set)) or dataclasses.is_dataclass(default):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


def group(cls: type, prefix: str = "") -> Any:
    """A nested dataclass whose fields become flags named --<prefix><field-name>."""
    return field(default_factory=cls, metadata={"group_prefix": prefix})


def integer(lo: int, hi: int) -> Callable[[str], int]:
    """A parser for a whole number in [lo, hi] (argparse prints its error in one line)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {value}")
        return value
    parse.__name__ = "integer"
    return parse


def number(lo: float, hi: float, *, low_open: bool = False) -> Callable[[str], float]:
    """A parser for a finite number in [lo, hi] (in (lo, hi] with low_open)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (lo < value if low_open else lo <= value) or not value <= hi:
            raise argparse.ArgumentTypeError(f"must be in {'(' if low_open else '['}{lo:g}, {hi:g}], got {text}")
        return value
    parse.__name__ = "number"
    return parse


def megabytes(hi: float, min_bytes: int = 1024) -> Callable[[str], float]:
    """A parser for a size in MB (MiB) in (0, hi] that is at least `min_bytes` bytes once counted in bytes."""
    within = number(0.0, hi, low_open=True)

    def parse(text: str) -> float:
        value = within(text)
        if int(value * 1024 * 1024) < min_bytes:  # 1e-300 is above 0 but is 0 bytes
            raise argparse.ArgumentTypeError(f"must be at least {min_bytes} bytes ({min_bytes / 1024 / 1024:g} MB), "
                                             f"got {text}")
        return value
    parse.__name__ = "megabytes"
    return parse


positive_int = integer(1, 1_000_000)
positive_float = number(0.0, 1e6, low_open=True)
non_negative_float = number(0.0, 1e6)
seconds = number(0.0, 86_400.0, low_open=True)  # a day at most: beyond, asyncio's timers misbehave
port_number = integer(0, 65535)


def layer_list(text: str) -> tuple[int, ...]:
    try:
        layers = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated layer indices, e.g. 15,16; got {text!r}") from None
    if not layers:
        raise argparse.ArgumentTypeError("name at least one layer")
    return layers


@dataclass
class Limits:
    max_message_mb: float = setting(8.0, "largest accepted request (at most 1024: gRPC's lengths are 32-bit)",
                                    parse=megabytes(1024.0))
    max_inflight_mb: float = setting(
        128.0, "memory the partly received websocket frames of all connections may take together; the connection "
               "whose frame would go beyond is closed (code 1013)", parse=megabytes(65536.0))
    max_queue: int = setting(256, "queued requests before answering 'overloaded'", parse=integer(1, 1_000_000))
    request_timeout_s: float = setting(30.0, "a request without its result by then is answered DEADLINE_EXCEEDED",
                                       parse=seconds)

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * 1024 * 1024)

    @property
    def max_inflight_bytes(self) -> int:
        return int(self.max_inflight_mb * 1024 * 1024)


@dataclass(frozen=True)
class ConnectionLimits:
    handshake_timeout_s: float = setting(
        10.0, "drop a connection whose TLS handshake or request head (gRPC: HTTP/2 handshake, a new stream's first "
              "request) is not complete by then", parse=seconds)
    idle_timeout_s: float = setting(
        300.0, "close a websocket session (gRPC: a connection without calls, a stream) silent this long",
        parse=seconds)
    max_connections: int = setting(
        256, "concurrent websocket/HTTP connections that have shown the api key (503 beyond) and concurrent gRPC "
             "calls past their first message", parse=integer(1, 100_000))
    max_pending_per_peer: int = setting(
        16, "connections (gRPC: calls) one peer address may hold before a request has shown the api key (gRPC: "
            "before the first message); beyond, closed at once (HTTP: 503), /healthz and /readyz excepted",
        parse=integer(1, 100_000))
    max_pending: int = setting(
        64, "connections (gRPC: calls) all peers together may hold so; beyond, a newcomer evicts the oldest of the "
            "address holding the most", parse=integer(1, 100_000))


@dataclass(frozen=True)
class CCROverrides:
    """CCR settings over the checkpoint's own (None: the checkpoint's)."""

    placement: str | None = setting(
        None, "CCR inside the backbone pass (forward, the paper's) or on its KV cache after it (cache); "
              "default: the checkpoint's", choices=PLACEMENTS)
    eps_mode: str | None = setting(
        None, "bias directions: eigenvalue > eps * max|eigenvalue| (relative) or > eps (absolute); "
              "default: the checkpoint's", choices=EPS_MODES)
    eps: float | None = setting(None, "CCR eigenvalue threshold (default: the checkpoint's)", parse=non_negative_float)
    top_k: int | None = setting(None, "most bias directions per K/V head (default: the checkpoint's)",
                                parse=positive_int)
    layers: tuple[int, ...] | None = setting(
        None, "backbone layers whose K/V CCR cleans, e.g. 15,16 (default: the checkpoint's)", parse=layer_list)
    solver: str | None = setting(None, "eigensolver for the covariance difference: " +
                                 "; ".join(f"{name}: {s.doc}" for name, s in SOLVERS.items()), choices=tuple(SOLVERS))


@dataclass(frozen=True)
class RayOptions:
    enabled: bool = setting(False, "serve through Ray Serve replicas (same endpoints here)", flag="--ray")
    address: str | None = setting(None, 'Ray cluster ("auto": a running one; default: start one)', flag="--ray-address")
    replicas: int = setting(1, "Ray Serve replicas (the maximum with --autoscale)", parse=positive_int)
    num_gpus_per_replica: float | None = setting(
        None, "GPUs per replica, fractions allowed (default: 1 with --device cuda, else 0)", parse=non_negative_float)
    num_cpus_per_replica: float = setting(1.0, "CPUs per replica", parse=non_negative_float)
    autoscale: bool = setting(False, "scale 1..--replicas on ongoing requests (target: one full batch per replica)")


@dataclass(frozen=True)
class TLSOptions:
    cert: str | None = setting(None, "PEM certificate: serve websocket/HTTP and gRPC over TLS")
    key: str | None = setting(None, "PEM private key of --tls-cert")
    client_ca: str | None = setting(None, "PEM CA: require client certificates signed by it (mutual TLS)")


@dataclass
class ServeConfig:
    ckpt: str | None = setting(
        None, f"(default: ${CKPT_ENV}) pi0.5 checkpoint: a directory, a hub repo id org/name[@revision] (from the hub "
              "cache or downloaded; HF_HUB_OFFLINE, HF_HOME/HF_HUB_CACHE and HF_TOKEN apply), or a bundled one: "
              "tiny (default, random weights), libero-object (trained here on LIBERO-object's tasks 0-1), or reach, "
              "reach-plain and reach-control (the reaching world's CofactVLA fine-tune, plain fine-tune and control)",
        env=CKPT_ENV)
    require_ckpt: bool = setting(
        False, f"refuse to start without --ckpt or ${CKPT_ENV} (instead of serving the bundled tiny model)")
    tokenizer: str | None = setting(
        None, "tokenizer directory, overriding the checkpoint's (default: its tokenizer/, else the one its "
              "preprocessor names, e.g. the gated google/paligemma-3b-pt-224, from the hub cache or the hub)")
    stats: str | None = setting(
        None, "normalisation statistics for a checkpoint that ships none (lerobot/pi05_base): a LeRobotDataset "
              "directory, its meta/stats.json, or a hub dataset id org/name[@revision]")
    check: bool = setting(
        False, "print the checkpoint's features, how wire keys feed them, sizes, statistics and tokenizer, "
               "then exit (0: usable, 2: a problem); starts no server")
    device: str | None = setting(None, "cuda when available, else cpu")
    dtype: str | None = setting(None, "bfloat16 on CUDA, float32 on CPU by default", choices=("float32", "bfloat16"))
    host: str = setting("127.0.0.1", "address the websocket/HTTP and gRPC servers listen on")
    port: int = setting(8000, "websocket (openpi protocol) + HTTP port (0: any free port)", parse=port_number)
    grpc_port: int = setting(50051, "gRPC port (0: any free port, -1: off)", parse=integer(-1, 65535))
    max_batch: int = setting(16, "requests per model batch (1: serial, like openpi)", parse=integer(1, 4096))
    max_wait_ms: float = setting(5.0, "longest wait of a batch's oldest request", parse=number(0.0, 10_000.0))
    mode: str = setting(DEFAULT_MODE, "default action-level mode: " +
                        "; ".join(f"{m.name}: {m.doc}" for m in GUIDANCE_MODES.values()), choices=tuple(GUIDANCE_MODES))
    gamma: float = setting(DEFAULT_GAMMA, "default guidance scale", parse=number(*PARAMETER_RANGES["gamma"]))
    beta: float = setting(DEFAULT_BETA, "default CCR strength (0: off)", parse=number(*PARAMETER_RANGES["beta"]))
    api_key: str | None = setting(None, f"require this key on every transport (default: ${API_KEY_ENV})",
                                  env=API_KEY_ENV)
    threads: int | None = setting(None, "torch CPU threads (default: torch's choice)", parse=positive_int)
    key_map: str | None = setting(
        None, "wire keys -> checkpoint features: a preset (pi05_libero, pi05_base: openpi's LIBERO keys onto those "
              'checkpoints), or JSON (a string or a file), e.g. \'{"observation/image": '
              '"observation.images.base_0_rgb", "observation.images.right_wrist_0_rgb": null}\' (null: that camera '
              "stays empty, masked). Default: the checkpoint's wire_keys, else a preset matching its cameras, else "
              "openpi's LIBERO keys in order")
    metrics_public: bool = setting(
        False, "serve /metrics without the api key (it names the checkpoint; /healthz, /readyz are always open)")
    drain_timeout_s: float = setting(30.0, "on SIGTERM, how long requests in flight may still take",
                                     parse=number(0.0, 86_400.0))
    log_level: str = setting("INFO", "logging level", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    limits: Limits = group(Limits)
    connections: ConnectionLimits = group(ConnectionLimits)
    ccr: CCROverrides = group(CCROverrides, "ccr-")
    engine: EngineOptions = group(EngineOptions)
    ray: RayOptions = group(RayOptions)
    tls: TLSOptions = group(TLSOptions, "tls-")

    @property
    def defaults(self) -> CofactParams:
        """What a request gets for the parameters it leaves out (InvalidParams when out of range)."""
        return CofactParams(mode=self.mode, gamma=self.gamma, beta=self.beta)

    @property
    def tls_files(self):
        from cofact_server.serving.listeners import TLSFiles

        return TLSFiles(self.tls.cert, self.tls.key, self.tls.client_ca) if self.tls.cert else None


def add_flags(parser: argparse.ArgumentParser, cls: type = ServeConfig, prefix: str = "") -> None:
    """One flag per setting of `cls` and of its groups (each group a section of --help)."""
    hints = typing.get_type_hints(cls)
    target = parser if not prefix and cls is ServeConfig else parser.add_argument_group(cls.__name__)
    for f in dataclasses.fields(cls):
        if "group_prefix" in f.metadata:
            add_flags(parser, hints[f.name], f.metadata["group_prefix"])
            continue
        meta = f.metadata
        name = meta.get("flag") or "--" + prefix + f.name.replace("_", "-")
        default = os.environ.get(meta["env"]) or f.default if meta.get("env") else f.default
        if hints[f.name] is bool:
            target.add_argument(name, dest=_dest(prefix, f.name), action="store_true", help=meta["help"])
            continue
        parse = meta.get("parse") or _scalar_type(hints[f.name])
        target.add_argument(name, dest=_dest(prefix, f.name), type=parse, default=default, choices=meta.get("choices"),
                            help=meta["help"])


def from_args(args: argparse.Namespace, cls: type = ServeConfig, prefix: str = "") -> Any:
    """The config the parsed flags describe."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if "group_prefix" in f.metadata:
            values[f.name] = from_args(args, hints[f.name], f.metadata["group_prefix"])
        else:
            values[f.name] = getattr(args, _dest(prefix, f.name))
    return cls(**values)


def _dest(prefix: str, name: str) -> str:
    return (prefix.replace("-", "_") + name) if prefix else name


def _scalar_type(hint: Any) -> Callable[[str], Any]:
    options = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    return options[0] if options[0] in (int, float, str) else str
