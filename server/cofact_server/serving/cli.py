"""`cofact-serve`: the batched CofactVLA inference server."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

from cofact_server.model.ccr import EPS_MODES, PLACEMENTS, SOLVERS
from cofact_server.model.params import MODE_CODES, CofactParams, InvalidParams
from cofact_server.serving.service import Limits

API_KEY_ENV = "COFACT_API_KEY"
CKPT_ENV = "COFACT_CKPT"


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _layer_list(text: str) -> tuple[int, ...]:
    try:
        layers = tuple(sorted({int(x) for x in text.split(",") if x.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated layer indices, e.g. 15,16; got {text!r}") from None
    if not layers:
        raise argparse.ArgumentTypeError("name at least one layer")
    return layers


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cofact-serve", description=__doc__)
    p.add_argument("--ckpt", default=os.environ.get(CKPT_ENV) or None,
                   help=f"(default: ${CKPT_ENV}) pi0.5 checkpoint: a directory, a hub repo id org/name[@revision] (from the hub cache or "
                        "downloaded; HF_HUB_OFFLINE, HF_HOME/HF_HUB_CACHE and HF_TOKEN apply), or a bundled one: "
                        "tiny (default, random weights) or reach (trained on the confounded reaching world)")
    p.add_argument("--require-ckpt", action="store_true",
                   help=f"refuse to start without --ckpt or ${CKPT_ENV} (instead of serving the bundled tiny model)")
    p.add_argument("--tokenizer", default=None,
                   help="tokenizer directory, overriding the checkpoint's (default: its tokenizer/, else the one its "
                        "preprocessor names, e.g. the gated google/paligemma-3b-pt-224, from the hub cache or the hub)")
    p.add_argument("--check", action="store_true",
                   help="print the checkpoint's features, how wire keys feed them, sizes, statistics and tokenizer, "
                        "then exit (0: usable, 2: a problem); starts no server")
    p.add_argument("--device", default=None, help="cuda when available, else cpu")
    p.add_argument("--dtype", default=None, choices=["float32", "bfloat16"],
                   help="bfloat16 on CUDA, float32 on CPU by default")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000, help="websocket (openpi protocol) + HTTP port")
    p.add_argument("--grpc-port", type=int, default=50051, help="gRPC port (0: any free port, -1: off)")
    p.add_argument("--max-batch", type=int, default=16, help="requests per model batch (1: serial, like openpi)")
    p.add_argument("--max-wait-ms", type=float, default=5.0, help="longest wait of a batch's oldest request")
    p.add_argument("--mode", default="opg", choices=sorted(MODE_CODES), help="default action-level mode")
    p.add_argument("--gamma", type=float, default=2.0, help="default guidance scale")
    p.add_argument("--beta", type=float, default=0.15, help="default CCR strength (0: off)")
    p.add_argument("--api-key", default=os.environ.get(API_KEY_ENV),
                   help=f"require this key on every transport (default: ${API_KEY_ENV})")
    p.add_argument("--max-message-mb", type=float, default=8.0, help="largest accepted request")
    p.add_argument("--max-queue", type=int, default=256, help="queued requests before answering 'overloaded'")
    p.add_argument("--request-timeout-s", type=float, default=30.0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--ccr-placement", default=None, choices=PLACEMENTS,
                   help="CCR inside the backbone pass (forward, the paper's) or on its KV cache after it "
                        "(cache); default: the checkpoint's")
    p.add_argument("--ccr-eps-mode", default=None, choices=EPS_MODES,
                   help="bias directions: eigenvalue > eps * max|eigenvalue| (relative) or > eps (absolute); "
                        "default: the checkpoint's")
    p.add_argument("--ccr-eps", type=_non_negative_float, default=None,
                   help="CCR eigenvalue threshold (default: the checkpoint's)")
    p.add_argument("--ccr-top-k", type=_positive_int, default=None,
                   help="most bias directions per K/V head (default: the checkpoint's)")
    p.add_argument("--ccr-layers", type=_layer_list, default=None,
                   help="backbone layers whose K/V CCR cleans, e.g. 15,16 (default: the checkpoint's)")
    p.add_argument("--ccr-solver", default=None, choices=SOLVERS)
    p.add_argument("--key-map", default=None,
                   help="wire keys -> checkpoint features: a preset (pi05_libero, pi05_base: openpi's LIBERO keys onto "
                        'those checkpoints), or JSON (a string or a file), e.g. \'{"observation/image": '
                        '"observation.images.base_0_rgb", "observation.images.right_wrist_0_rgb": null}\' (null: that '
                        "camera stays empty, masked). Default: the checkpoint's wire_keys, else a preset matching its "
                        "cameras, else openpi's LIBERO keys in order")
    p.add_argument("--ray", action="store_true", help="serve through Ray Serve replicas (same endpoints here)")
    p.add_argument("--ray-address", default=None, help='Ray cluster ("auto": a running one; default: start one)')
    p.add_argument("--replicas", type=int, default=1, help="Ray Serve replicas (the maximum with --autoscale)")
    p.add_argument("--num-gpus-per-replica", type=float, default=None,
                   help="GPUs per replica, fractions allowed (default: 1 with --device cuda, else 0)")
    p.add_argument("--num-cpus-per-replica", type=float, default=1.0)
    p.add_argument("--autoscale", action="store_true",
                   help="scale 1..--replicas on ongoing requests (target: one full batch per replica)")
    p.add_argument("--tls-cert", default=None, help="PEM certificate: serve websocket/HTTP and gRPC over TLS")
    p.add_argument("--tls-key", default=None, help="PEM private key of --tls-cert")
    p.add_argument("--tls-client-ca", default=None,
                   help="PEM CA: require client certificates signed by it (mutual TLS)")
    p.add_argument("--handshake-timeout-s", type=float, default=10.0,
                   help="drop a connection whose request head (gRPC: HTTP/2 handshake) is not complete by then")
    p.add_argument("--idle-timeout-s", type=float, default=300.0,
                   help="close a websocket session (gRPC: a connection without calls) silent this long")
    p.add_argument("--max-connections", type=int, default=256,
                   help="concurrent websocket/HTTP connections (503 beyond) and concurrent gRPC calls")
    p.add_argument("--metrics-public", action="store_true",
                   help="serve /metrics without the api key (it names the checkpoint; /healthz, /readyz are always open)")
    p.add_argument("--log-level", default="WARNING")
    return p


def _connection_settings(args: argparse.Namespace):
    """-> (TLSFiles or None, ConnectionLimits), or SystemExit(2) with one line."""
    from cofact_server.serving.listeners import TLSFiles
    from cofact_server.serving.service import ConnectionLimits

    if bool(args.tls_cert) != bool(args.tls_key):
        _fail("--tls-cert and --tls-key go together")
    if args.tls_client_ca and not args.tls_cert:
        _fail("--tls-client-ca needs --tls-cert and --tls-key")
    for flag in ("handshake_timeout_s", "idle_timeout_s"):
        if not getattr(args, flag) > 0:
            _fail(f"--{flag.replace('_', '-')} must be > 0, got {getattr(args, flag):g}")
    if args.max_connections < 1:
        _fail(f"--max-connections must be >= 1, got {args.max_connections}")
    tls = TLSFiles(args.tls_cert, args.tls_key, args.tls_client_ca) if args.tls_cert else None
    return tls, ConnectionLimits(args.handshake_timeout_s, args.idle_timeout_s, args.max_connections)


def _fail(message: str) -> None:
    print(f"cofact-serve: {message}", file=sys.stderr)
    raise SystemExit(2)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _check_and_exit(args: argparse.Namespace) -> None:
    """--check: the report on stdout; exit 0 when the checkpoint is usable as configured, else 2."""
    from cofact_server.model.check import inspect_checkpoint
    from cofact_server.model.checkpoint import CheckpointError
    from cofact_server.model.key_maps import KeyMapError

    try:
        report = inspect_checkpoint(args.ckpt, args.key_map, args.tokenizer)
    except (CheckpointError, KeyMapError) as exc:
        _fail(_one_line(exc))
    print(report.text(), flush=True)
    raise SystemExit(2 if report.problems else 0)


def _preflight(args: argparse.Namespace) -> tuple[str, dict]:
    """Resolve the checkpoint (downloading it if need be) and check it as --check does, before any server
    starts: -> (its local directory, the key map to serve with), or one line and exit 2."""
    from cofact_server.model.check import inspect_checkpoint
    from cofact_server.model.checkpoint import CheckpointError
    from cofact_server.model.key_maps import KeyMapError

    try:
        report = inspect_checkpoint(args.ckpt, args.key_map, args.tokenizer)
    except (CheckpointError, KeyMapError) as exc:
        _fail(_one_line(exc))
    if report.problems:
        _fail(f"{report.path}: {'; '.join(report.problems)} (see --check)")
    return str(report.path), report.key_map


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        defaults = CofactParams(mode=args.mode, gamma=args.gamma, beta=args.beta)
    except InvalidParams as exc:
        raise SystemExit(f"cofact-serve: {exc}") from exc
    if args.require_ckpt and not args.ckpt:
        _fail(f"no checkpoint given: pass --ckpt or set {CKPT_ENV} (in Docker: -v /path/to/ckpt:/ckpt:ro "
              f"-e {CKPT_ENV}=/ckpt); the random tiny model is not served in its place")
    if args.check:
        _check_and_exit(args)
    tls, connections = _connection_settings(args)
    from cofact_server.serving.listeners import StartupError, bind_tcp

    try:  # before anything heavy, so a busy port or a bad certificate is reported at once
        if tls is not None:
            tls.check()
        web_socket = bind_tcp(args.host, args.port, "websocket/HTTP")
        if args.grpc_port > 0:
            bind_tcp(args.host, args.grpc_port, "gRPC").close()
    except StartupError as exc:
        _fail(str(exc))
    ckpt, wire_keys = _preflight(args)
    from cofact_server.serving.server import ServeConfig, serve

    device = args.device or _default_device()
    gpus = args.num_gpus_per_replica if args.num_gpus_per_replica is not None else float(device.startswith("cuda"))
    cfg = ServeConfig(
        ray=args.ray, ray_address=args.ray_address, replicas=args.replicas, ray_num_gpus=gpus,
        ray_num_cpus=args.num_cpus_per_replica, ray_autoscale=args.autoscale,
        ckpt=ckpt, tokenizer=args.tokenizer, device=device, dtype=args.dtype, host=args.host, port=args.port,
        grpc_port=args.grpc_port, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, defaults=defaults,
        api_key=args.api_key, threads=args.threads, ccr_placement=args.ccr_placement, ccr_eps_mode=args.ccr_eps_mode,
        ccr_eps=args.ccr_eps, ccr_top_k=args.ccr_top_k, ccr_solver=args.ccr_solver, ccr_layers=args.ccr_layers,
        wire_keys=wire_keys,
        limits=Limits(int(args.max_message_mb * 1024 * 1024), args.max_queue, args.request_timeout_s))
    cfg.tls, cfg.connections, cfg.metrics_public = tls, connections, args.metrics_public
    try:
        asyncio.run(serve(cfg, web_socket))
    except StartupError as exc:
        _fail(str(exc))
    # Every request is answered and every transport closed; the interpreter's own teardown of torch and
    # grpc would take seconds more, so a SIGTERM'd server exits here.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
