"""Assembling and running cofact-serve: load the checkpoint, start the batcher and both
transports on one event loop, drain on SIGTERM."""

from __future__ import annotations

import asyncio
import functools
import logging
import socket

import uvicorn

from cofact_server.model.checkpoints.loading import VerifiedModel
from cofact_server.serving.backend_start import start_backend
from cofact_server.serving.config import ServeConfig
from cofact_server.serving.connection_guard import guarded_protocols
from cofact_server.serving.errors import StartupError
from cofact_server.serving.grpc_transport import create_grpc_server
from cofact_server.serving.http_app import create_app
from cofact_server.serving.listeners import bind_tcp
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.plan import ServingPlan
from cofact_server.serving.service import CofactService

log = logging.getLogger("cofact_server")


class _Uvicorn(uvicorn.Server):
    """uvicorn that, on the first SIGINT/SIGTERM, drains the batcher before it stops."""

    def __init__(self, config: uvicorn.Config, loop: asyncio.AbstractEventLoop, on_first_exit,
                 handshake_s: float = 10.0):
        super().__init__(config)
        self._handshake_s = handshake_s
        self._loop = loop
        self._on_first_exit = on_first_exit
        self._draining = False

    async def startup(self, sockets=None) -> None:
        """uvicorn's start-up, with asyncio's TLS handshake timeout set to --handshake-timeout-s (uvicorn does
        not pass one, so a stalled TLS handshake would be held for asyncio's default of 60 s)."""
        loop = asyncio.get_running_loop()
        if self.config.ssl is None:
            return await super().startup(sockets)
        loop.create_server = functools.partial(loop.create_server, ssl_handshake_timeout=self._handshake_s)
        try:
            await super().startup(sockets)
        finally:
            del loop.create_server  # the loop's own method again

    def handle_exit(self, sig, frame) -> None:
        if self._draining or not self.started:  # a second signal, or one during start-up: stop now
            return super().handle_exit(sig, frame)
        self._draining = True
        self._loop.call_soon_threadsafe(self._on_first_exit)


def web_config(cfg: ServeConfig, service: CofactService) -> uvicorn.Config:
    http, ws = guarded_protocols(cfg.connections, cfg.limits.max_inflight_bytes, service.accepts)
    # websockets' own frame limit (max_size) refuses a frame on its declared length, before its payload is
    # read (close 1009). The graceful timeout only covers replies already computed: the batcher has drained by then.
    return uvicorn.Config(create_app(service), host=cfg.host, port=cfg.port, log_level="warning", http=http, ws=ws,
                          ws_max_size=cfg.limits.max_message_bytes, lifespan="off", timeout_graceful_shutdown=1,
                          timeout_keep_alive=min(5, cfg.connections.idle_timeout_s),
                          **(tls.uvicorn_options() if (tls := cfg.tls_files) else {}))


async def serve(cfg: ServeConfig, plan: ServingPlan, web_socket: socket.socket | None = None,
                verified: VerifiedModel | None = None) -> None:
    """Run until SIGTERM/SIGINT. Raises StartupError (before loading anything) for a busy port or bad TLS files.

    `plan`: what to serve (plan.py); `web_socket`: the websocket/HTTP port already bound by the caller (else bound
    here); `verified`: the model the pre-serve check built, for the load.
    """
    tls = cfg.tls_files
    if tls is not None:
        tls.check()
    metrics = ServerMetrics()
    service = CofactService(cfg.defaults, metrics, cfg.limits, cfg.api_key, cfg.connections, cfg.metrics_public)
    web_socket = web_socket or bind_tcp(cfg.host, cfg.port, "websocket/HTTP")
    grpc_server, grpc_port = (None, None)
    try:
        if cfg.grpc_port >= 0:
            grpc_server, grpc_port = create_grpc_server(service, cfg.host, cfg.grpc_port, tls)
    except BaseException:
        web_socket.close()
        raise
    if grpc_server is not None:
        await grpc_server.start()
    loop = asyncio.get_running_loop()
    drained = asyncio.Event()

    async def drain_then_exit() -> None:
        t0 = loop.time()
        log.info("shutting down: no new requests, finishing %d in flight", service.inflight)
        await service.drain(cfg.drain_timeout_s)
        if grpc_server is not None:  # every accepted request has its answer: streams waiting for input just end
            await grpc_server.stop(grace=0.5)
        web.should_exit = True
        drained.set()
        log.info("drained in %.2f s", loop.time() - t0)

    web = _Uvicorn(web_config(cfg, service), loop, lambda: loop.create_task(drain_then_exit()),
                   cfg.connections.handshake_timeout_s)
    web_task = loop.create_task(web.serve(sockets=[web_socket]))
    while not web.started and not web_task.done():
        await asyncio.sleep(0.02)
    if web_task.done():
        await web_task
        return

    t0 = loop.time()
    try:
        started = await start_backend(cfg, plan, metrics, verified)
    except StartupError:
        raise
    except Exception as exc:  # a checkpoint that --check could not see is broken (a torn file, a bad config)
        log.debug("loading the checkpoint failed", exc_info=True)
        raise StartupError(f"cannot load the checkpoint {plan.checkpoint}: {type(exc).__name__}: {exc}") from exc
    meta = started.metadata
    metrics.model_info.info({"checkpoint": meta.checkpoint, "policy_type": meta.policy_type, "device": meta.device,
                             "backend": started.where})
    service.attach(started)
    d = cfg.defaults
    scheme = "https" if tls else "http"
    security = ("TLS with client certificates" if tls.client_ca else "TLS") if tls else "plaintext"
    grpc_where = f"grpc on {cfg.host}:{grpc_port}" if grpc_server is not None else "grpc off"
    log.info("cofact-serve ready: %s (%s on %s, %s; loaded and warmed in %.1f s) | ws+http on %s://%s:%d | %s | %s | "
             "max_batch=%d max_wait_ms=%g | defaults mode=%s gamma=%g beta=%g | api key %s",
             meta.checkpoint, meta.policy_type, meta.device, started.where, loop.time() - t0,
             scheme, cfg.host, web_socket.getsockname()[1], grpc_where, security, cfg.max_batch, cfg.max_wait_ms,
             d.mode, d.gamma, d.beta, "required" if cfg.api_key else "not required")
    await web_task
    if not drained.is_set() and grpc_server is not None:
        await grpc_server.stop(grace=0.5)
    await service.close()
    log.info("stopped")
