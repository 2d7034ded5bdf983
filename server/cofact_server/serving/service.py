"""What every transport shares: auth, request checking, the batcher call, replies and metrics.

Transports only translate between their wire format and `infer(observation dict) -> reply dict`.
"""

from __future__ import annotations

import hmac
import time
from dataclasses import dataclass
from typing import Any

from cofact_server.serving.batcher import DynamicBatcher
from cofact_server.serving.metrics import ServerMetrics, merge_expositions
from cofact_server.model.params import CofactParams
from cofact_server.serving.schema import InputSpec, RequestError, parse_request


@dataclass
class Limits:
    max_message_bytes: int = 8 * 1024 * 1024
    max_queue: int = 256
    request_timeout_s: float = 30.0


@dataclass(frozen=True)
class ConnectionLimits:
    handshake_timeout_s: float = 10.0  # accepted -> request head (websocket/HTTP) or HTTP/2 handshake (gRPC) done
    idle_timeout_s: float = 300.0  # a websocket session, or a gRPC connection without calls, doing nothing
    max_connections: int = 256  # concurrent websocket/HTTP connections; concurrent gRPC calls


class CofactService:
    def __init__(self, batcher: DynamicBatcher, spec: InputSpec, defaults: CofactParams,
                 metadata: dict[str, Any], metrics: ServerMetrics, limits: Limits, api_key: str | None = None,
                 connections: ConnectionLimits | None = None, metrics_public: bool = False):
        self.batcher = batcher
        self.spec = spec
        self.defaults = defaults
        self.metadata = metadata
        self.metrics = metrics
        self.limits = limits
        self.api_key = api_key or None
        self.connections = connections or ConnectionLimits()
        self.metrics_public = metrics_public  # /metrics names the checkpoint: behind the api key by default
        self.ready = False

    def authorized(self, presented: str | None) -> bool:
        """With an api key set, `presented` must be "Api-Key <key>" (openpi's header) or the bare key."""
        if self.api_key is None:
            return True
        if not presented:
            return False
        token = presented.removeprefix("Api-Key ").strip()
        return hmac.compare_digest(token.encode(), self.api_key.encode())

    def check_size(self, n_bytes: int) -> None:
        if n_bytes > self.limits.max_message_bytes:
            raise RequestError(f"message of {n_bytes} bytes exceeds the limit of {self.limits.max_message_bytes} bytes",
                               code="RESOURCE_EXHAUSTED")

    async def infer(self, observation: Any, transport: str, session: str | None = None) -> dict[str, Any]:
        """Serve one request: its reply, or a RequestError (already counted in the metrics)."""
        start = time.perf_counter()
        try:
            if not self.ready:
                raise RequestError("the model is not ready yet", code="UNAVAILABLE")
            features, params = parse_request(self.spec, observation, self.defaults)
            result = await self.batcher.submit(features, params, self.limits.request_timeout_s, session=session)
        except RequestError as exc:
            self.fail(transport, exc.code)
            raise
        total = time.perf_counter() - start
        self.metrics.request_success.labels(transport).inc()
        self.metrics.request_duration.labels(transport).observe(total)
        return {
            "actions": result.actions,
            "server_timing": {"infer_ms": result.compute_s * 1e3, "queue_ms": result.queue_s * 1e3,
                              "total_ms": total * 1e3, "batch_size": result.batch_size},
            "cofact": {"mode": params.mode, "gamma": params.gamma, "beta": params.beta, "seed": params.seed},
        }

    async def metrics_text(self) -> bytes:
        """This process's metrics plus, on a multi-replica backend, each replica's."""
        front = self.metrics.render()
        replicas = await self.batcher.replica_metrics() if self.batcher is not None else {}
        if not replicas:
            return front
        return merge_expositions(front, replicas)

    def fail(self, transport: str, reason: str) -> None:
        self.metrics.request_failure.labels(transport, reason).inc()
