"""Assembling and running cofact-serve: load the checkpoint, start the batcher and both
transports on one event loop, drain on SIGTERM."""

from __future__ import annotations

import asyncio
import logging
import socket
from dataclasses import dataclass, field

import torch
import uvicorn

from cofact_server.serving.batcher import DynamicBatcher
from cofact_server.model.checkpoint import load_policy
from cofact_server.serving.grpc_transport import create_grpc_server
from cofact_server.serving.connection_guard import guarded_protocols
from cofact_server.serving.http_app import create_app
from cofact_server.serving.listeners import StartupError, TLSFiles, bind_tcp
from cofact_server.model.lerobot_policy import CofactPI05Config
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.model.cofact_pi05 import CofactPI05
from cofact_server.model.params import CofactParams
from cofact_server.serving.schema import InputSpec
from cofact_server.serving.service import CofactService, ConnectionLimits, Limits
from cofact_server.serving.worker import PolicyWorker

log = logging.getLogger("cofact_server")


@dataclass
class ServeConfig:
    ckpt: str | None = None
    tokenizer: str | None = None  # a tokenizer directory overriding the checkpoint's
    device: str = "cpu"
    dtype: str | None = None
    host: str = "127.0.0.1"
    port: int = 8000
    grpc_port: int = 50051  # 0 picks a free port; -1 disables gRPC
    max_batch: int = 16
    max_wait_ms: float = 5.0
    defaults: CofactParams = field(default_factory=CofactParams)
    api_key: str | None = None
    limits: Limits = field(default_factory=Limits)
    threads: int | None = None
    # CCR settings over the checkpoint's (None: the checkpoint's own)
    ccr_placement: str | None = None
    ccr_eps_mode: str | None = None
    ccr_eps: float | None = None
    ccr_top_k: int | None = None
    ccr_solver: str | None = None
    ccr_layers: tuple[int, ...] | None = None
    wire_keys: dict[str, str] | None = None
    drain_timeout_s: float = 30.0
    tls: TLSFiles | None = None  # on every transport when set
    connections: ConnectionLimits = field(default_factory=ConnectionLimits)
    metrics_public: bool = False  # /metrics without the api key
    # Ray Serve: replicas of the worker + batcher, this process keeps the transports
    ray: bool = False
    ray_address: str | None = None
    replicas: int = 1
    ray_num_gpus: float = 0.0
    ray_num_cpus: float = 1.0
    ray_autoscale: bool = False


def build_worker(cfg: ServeConfig) -> PolicyWorker:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    loaded = load_policy(cfg.ckpt, device=cfg.device, dtype=cfg.dtype, tokenizer=cfg.tokenizer)
    engine = CofactPI05(loaded)
    try:
        engine.ccr = engine.ccr.overridden(placement=cfg.ccr_placement, eps_mode=cfg.ccr_eps_mode, eps=cfg.ccr_eps,
                                           top_k=cfg.ccr_top_k, solver=cfg.ccr_solver,
                                           layers=cfg.ccr_layers).check_depth(engine.depth)
    except ValueError as exc:
        raise StartupError(f"--ccr-layers: {exc}") from exc
    pc = loaded.policy.config
    wire_keys = cfg.wire_keys or (pc.wire_keys if isinstance(pc, CofactPI05Config) else None)
    spec = InputSpec.for_checkpoint(engine.image_keys, engine.state_dim, wire_keys)
    return PolicyWorker(engine, spec, cfg.defaults)


class _Uvicorn(uvicorn.Server):
    """uvicorn that, on the first SIGINT/SIGTERM, drains the batcher before it stops."""

    def __init__(self, config: uvicorn.Config, loop: asyncio.AbstractEventLoop, on_first_exit):
        super().__init__(config)
        self._loop = loop
        self._on_first_exit = on_first_exit
        self._draining = False

    def handle_exit(self, sig, frame) -> None:
        if self._draining or not self.started:  # a second signal, or one during start-up: stop now
            return super().handle_exit(sig, frame)
        self._draining = True
        self._loop.call_soon_threadsafe(self._on_first_exit)


def web_config(cfg: ServeConfig, service: CofactService) -> uvicorn.Config:
    http, ws = guarded_protocols(cfg.connections)
    # websockets' own frame limit sits above ours, so an oversized frame still gets a clear error frame.
    # The graceful timeout only covers replies already computed: the batcher has drained by then.
    return uvicorn.Config(create_app(service), host=cfg.host, port=cfg.port, log_level="warning", http=http, ws=ws,
                          ws_max_size=4 * cfg.limits.max_message_bytes, lifespan="off", timeout_graceful_shutdown=1,
                          timeout_keep_alive=min(5, cfg.connections.idle_timeout_s),
                          **(cfg.tls.uvicorn_options() if cfg.tls else {}))


async def start_backend(cfg: ServeConfig, metrics: ServerMetrics):
    """-> (backend, input spec, metadata, where it runs): the model loaded, warmed and batching."""
    loop = asyncio.get_running_loop()
    if cfg.ray:
        from cofact_server.serving.ray_serve import start_ray_backend

        batcher, spec, metadata = await loop.run_in_executor(None, start_ray_backend, cfg)
        return batcher, spec, metadata, f"{cfg.replicas} Ray Serve replica(s){' (autoscaling)' if cfg.ray_autoscale else ''}"
    worker = await loop.run_in_executor(None, build_worker, cfg)
    batcher = DynamicBatcher(worker.run_batch, cfg.max_batch, cfg.max_wait_ms / 1e3, cfg.limits.max_queue, metrics)
    await batcher.run_in_worker(worker.warmup)  # on the thread that will run every batch
    batcher.start()
    return batcher, worker.spec, worker.metadata(), "in process"


async def serve(cfg: ServeConfig, web_socket: socket.socket | None = None) -> None:
    """Run until SIGTERM/SIGINT. Raises StartupError (before loading anything) for a busy port or bad TLS files.

    `web_socket`: the websocket/HTTP port already bound by the caller (else bound here).
    """
    if cfg.tls is not None:
        cfg.tls.check()
    metrics = ServerMetrics()
    # The service exists before the model does, so /healthz and /readyz answer while it loads.
    service = CofactService(None, None, cfg.defaults, {}, metrics, cfg.limits, cfg.api_key,  # type: ignore[arg-type]
                            cfg.connections, cfg.metrics_public)
    web_socket = web_socket or bind_tcp(cfg.host, cfg.port, "websocket/HTTP")
    grpc_server, grpc_port = (None, None)
    try:
        if cfg.grpc_port >= 0:
            grpc_server, grpc_port = create_grpc_server(service, cfg.host, cfg.grpc_port, cfg.tls)
    except BaseException:
        web_socket.close()
        raise
    if grpc_server is not None:
        await grpc_server.start()
    loop = asyncio.get_running_loop()
    drained = asyncio.Event()

    async def drain_then_exit() -> None:
        t0 = loop.time()
        log.warning("shutting down: no new requests, finishing %d in flight",
                    service.batcher.inflight if service.batcher else 0)
        if service.batcher is not None:
            await service.batcher.drain(cfg.drain_timeout_s)
        service.ready = False
        metrics.ready.set(0)
        if grpc_server is not None:  # every accepted request has its answer: streams waiting for input just end
            await grpc_server.stop(grace=0.5)
        web.should_exit = True
        drained.set()
        log.info("drained in %.2f s", loop.time() - t0)

    web = _Uvicorn(web_config(cfg, service), loop, lambda: loop.create_task(drain_then_exit()))
    web_task = loop.create_task(web.serve(sockets=[web_socket]))
    while not web.started and not web_task.done():
        await asyncio.sleep(0.02)
    if web_task.done():
        await web_task
        return

    t0 = loop.time()
    batcher, spec, metadata, where = await start_backend(cfg, metrics)
    service.batcher, service.spec, service.metadata = batcher, spec, metadata
    metrics.model_info.info({"checkpoint": metadata["checkpoint"], "policy_type": metadata["policy_type"],
                             "device": metadata["device"], "backend": where})
    service.ready = True
    metrics.ready.set(1)
    d = cfg.defaults
    scheme = "https" if cfg.tls else "http"
    tls = ("TLS with client certificates" if cfg.tls.client_ca else "TLS") if cfg.tls else "plaintext"
    grpc_where = f"grpc on {cfg.host}:{grpc_port}" if grpc_server is not None else "grpc off"
    log.warning("cofact-serve ready: %s (%s on %s, %s; loaded and warmed in %.1f s) | ws+http on %s://%s:%d | %s | %s | "
                "max_batch=%d max_wait_ms=%g | defaults mode=%s gamma=%g beta=%g | api key %s",
                metadata["checkpoint"], metadata["policy_type"], metadata["device"], where, loop.time() - t0,
                scheme, cfg.host, web_socket.getsockname()[1], grpc_where, tls, cfg.max_batch, cfg.max_wait_ms, d.mode, d.gamma, d.beta,
                "required" if cfg.api_key else "not required")
    await web_task
    if not drained.is_set() and grpc_server is not None:
        await grpc_server.stop(grace=0.5)
    await batcher.close()
    log.info("stopped")
