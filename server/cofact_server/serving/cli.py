"""`cofact-serve`: the batched CofactVLA inference server."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

from cofact_server.cuda_build import cuda_unusable_reason
from cofact_server.model.engine.options import EngineOptionError
from cofact_server.model.params import InvalidParams
from cofact_server.serving.config import API_KEY_ENV, CKPT_ENV, ServeConfig, add_flags, from_args


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class OneLineParser(argparse.ArgumentParser):
    """A bad flag is one line on stderr and exit 2 (not the usage block)."""

    def error(self, message: str):
        _fail(f"{message} (see --help)")


def parser() -> argparse.ArgumentParser:
    """cofact-serve's flags, generated from ServeConfig (config.py)."""
    p = OneLineParser(prog="cofact-serve", description=__doc__)
    add_flags(p)
    return p


def _check_combinations(cfg: ServeConfig) -> None:
    """Settings that are fine alone but not together: one line and exit 2."""
    if bool(cfg.tls.cert) != bool(cfg.tls.key):
        _fail("--tls-cert and --tls-key go together")
    if cfg.tls.client_ca and not cfg.tls.cert:
        _fail("--tls-client-ca needs --tls-cert and --tls-key")
    try:
        _ = cfg.defaults  # checks the default mode/gamma/beta
    except InvalidParams as exc:
        _fail(str(exc))
    try:
        import torch

        device = torch.device(cfg.device)
        if device.type == "cuda" and (reason := cuda_unusable_reason()):
            _fail(f"--device {cfg.device}: {reason}")
        engine = cfg.engine.check_device(device)
    except (EngineOptionError, RuntimeError) as exc:
        _fail(f"--device {cfg.device}: {_one_line(exc)}")
    try:
        engine.for_max_batch(cfg.max_batch)
    except EngineOptionError as exc:
        _fail(_one_line(exc))
    if cfg.api_key == "" or (cfg.api_key is None and os.environ.get(API_KEY_ENV) == ""):
        _fail(f"the api key (--api-key or ${API_KEY_ENV}) is empty, which would serve without authentication; "
              f"give a key, or set neither to serve without one")
    if cfg.api_key is not None and (cfg.api_key != cfg.api_key.strip() or not cfg.api_key.isprintable()
                                    or not cfg.api_key.isascii()):
        _fail(f"the api key (--api-key or ${API_KEY_ENV}) holds whitespace at its ends or non-printable or "
              f"non-ASCII characters (a trailing newline?), which no client could send in a header; remove them")
    if cfg.require_ckpt and not cfg.ckpt:
        _fail(f"no checkpoint given: pass --ckpt or set {CKPT_ENV} (in Docker: -v /path/to/ckpt:/ckpt:ro "
              f"-e {CKPT_ENV}=/ckpt); the random tiny model is not served in its place")


def _fail(message: str) -> None:
    print(f"cofact-serve: {message}", file=sys.stderr)
    raise SystemExit(2)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _check_and_exit(cfg: ServeConfig) -> None:
    """--check: the report on stdout; exit 0 when the checkpoint is usable as configured, else 2."""
    from cofact_server.model.checkpoints.check import inspect_checkpoint
    from cofact_server.model.checkpoints.key_maps import KeyMapError
    from cofact_server.model.lerobot_type.locate import CheckpointError

    try:
        report = inspect_checkpoint(cfg.ckpt, cfg.key_map, cfg.tokenizer, stats=cfg.stats)
    except (CheckpointError, KeyMapError) as exc:
        _fail(_one_line(exc))
    print(report.text(), flush=True)
    raise SystemExit(2 if report.problems else 0)


def _preflight(cfg: ServeConfig):
    """Resolve the checkpoint (downloading it if need be), check it as --check does and resolve the serving plan,
    before any server starts: -> (the plan, the model the check built), or one line and exit 2."""
    from cofact_server.model.checkpoints.key_maps import KeyMapError
    from cofact_server.model.lerobot_type.locate import CheckpointError
    from cofact_server.serving.plan import PlanError, resolve_plan

    try:
        return resolve_plan(cfg)
    except (CheckpointError, KeyMapError, PlanError, EngineOptionError) as exc:
        _fail(_one_line(exc))


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    try:
        cfg = from_args(args)
    except EngineOptionError as exc:
        _fail(str(exc))
    logging.basicConfig(level=cfg.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        force=True)  # libraries imported on the way may have configured the root logger
    cfg.device = cfg.device or _default_device()
    _check_combinations(cfg)
    if cfg.check:
        _check_and_exit(cfg)
    from cofact_server.serving.errors import StartupError
    from cofact_server.serving.listeners import bind_tcp

    try:  # before anything heavy, so a busy port or a bad certificate is reported at once
        if (tls := cfg.tls_files) is not None:
            tls.check()
        web_socket = bind_tcp(cfg.host, cfg.port, "websocket/HTTP")
        if cfg.grpc_port > 0:
            bind_tcp(cfg.host, cfg.grpc_port, "gRPC").close()
    except StartupError as exc:
        _fail(str(exc))
    plan, verified = _preflight(cfg)
    from cofact_server.serving.server import serve

    try:
        asyncio.run(serve(cfg, plan, web_socket, verified))
    except StartupError as exc:
        print(f"cofact-serve: {_one_line(exc)}", file=sys.stderr, flush=True)
        os._exit(2)  # the transports' threads may still be up: exit without waiting for them
    # Every request is answered and every transport closed; the interpreter's own teardown of torch and
    # grpc would take seconds more, so a SIGTERM'd server exits here.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
