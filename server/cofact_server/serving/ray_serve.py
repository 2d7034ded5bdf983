"""cofact-serve on Ray Serve: the same policy worker and DynamicBatcher in every replica, the same
websocket/gRPC/HTTP front in the cofact-serve process, so clients cannot tell the difference.

- Unary requests are spread over the replicas by Serve's router; a websocket or StreamInfer
  session is pinned to one replica through Serve's model multiplexing (the session id is the
  "model id"), so its requests keep landing where its first one did.
- A request whose replica dies is retried by the front on another replica (a new pin for its
  session): clients see at most a slower answer.
- Replicas post their Prometheus text and readiness to one named actor every second; the front's
  /metrics merges them (label replica="<id>") and /readyz lists the replicas.
Ray moves requests between the front and the replicas with its own serialisation, inside the
cluster; what crosses the network to clients is still only msgpack and protobuf.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
import uuid
from typing import Any

import ray
from ray import serve

from cofact_client.metadata import ServerMetadata
from cofact_server.model.params import CofactParams
from cofact_server.serving.backend import InferResult
from cofact_server.serving.config import ServeConfig
from cofact_server.serving.metrics import ServerMetrics
from cofact_server.serving.plan import ServingPlan
from cofact_server.serving.schema import RequestError
from cofact_server.serving.warm_start import start_warm_batcher

BOARD_NAME, NAMESPACE = "cofact-metrics-board", "cofact"
APP_NAME = "cofact"
RETRIES_ON_REPLICA_FAILURE = 3
log = logging.getLogger(__name__)


@ray.remote(num_cpus=0)
class MetricsBoard:
    """What each replica last said about itself: readiness, its queue and its Prometheus text."""

    def __init__(self) -> None:
        self.replicas: dict[str, dict[str, Any]] = {}

    def post(self, replica: str, ready: bool, text: bytes, queued: int = 0) -> None:
        self.replicas[replica] = {"ready": ready, "text": text, "queued": queued, "time": time.time()}

    def snapshot(self) -> dict[str, dict[str, Any]]:
        return self.replicas


@serve.deployment(name="PolicyReplica")
class PolicyReplica:
    async def __init__(self, plan: ServingPlan) -> None:  # Serve runs it on the replica's event loop
        self.metrics = ServerMetrics()
        self.replica_id = serve.get_replica_context().replica_id.unique_id
        self.worker, self.batcher = await start_warm_batcher(plan, self.metrics)
        self.metrics.ready.set(1)
        self.board = ray.get_actor(BOARD_NAME, namespace=NAMESPACE)
        self._reporter = asyncio.get_running_loop().create_task(self._report())

    async def _report(self) -> None:
        while True:
            self.board.post.remote(self.replica_id, True, self.metrics.render(), self.batcher.queued)
            await asyncio.sleep(1.0)

    def describe(self) -> ServerMetadata:
        return self.worker.metadata()

    @serve.multiplexed(max_num_models_per_replica=4096)
    async def pin(self, session: str) -> str:
        return session  # nothing to load: the pin only steers the router

    async def infer(self, features: dict[str, Any], params: CofactParams, timeout_s: float) -> dict[str, Any]:
        session = serve.get_multiplexed_model_id()
        if session:
            await self.pin(session)
        result = await self.batcher.submit(features, params, timeout_s)
        return {"actions": result.actions, "queue_s": result.queue_s, "compute_s": result.compute_s,
                "batch_size": result.batch_size, "replica": self.replica_id}


class RayServeBackend:
    """The Backend (backend.py) whose model runs in Ray Serve replicas."""

    def __init__(self, handle, board, replicas: int, owns_cluster: bool):
        self.handle, self.board, self.replicas = handle, board, replicas
        self.owns_cluster = owns_cluster  # started a local Ray instance: stop it on close
        self._inflight = 0
        self._accepting = True
        self._sessions: dict[str, str] = {}

    @property
    def inflight(self) -> int:
        return self._inflight

    async def submit(self, features: dict[str, Any], params: CofactParams, timeout_s: float | None = None,
                     session: str | None = None) -> InferResult:
        if not self._accepting:
            raise RequestError("the server is shutting down", code="UNAVAILABLE")
        self._inflight += 1
        try:
            for attempt in range(RETRIES_ON_REPLICA_FAILURE + 1):
                handle = self.handle
                if session is not None:
                    pin = self._sessions.setdefault(session, uuid.uuid4().hex)
                    handle = handle.options(multiplexed_model_id=pin)
                try:
                    out = await asyncio.wait_for(handle.infer.remote(features, params, timeout_s),
                                                 timeout_s)
                    return InferResult(out["actions"], out["queue_s"], out["compute_s"], out["batch_size"])
                except TimeoutError:
                    raise RequestError(f"no result within the request timeout of {timeout_s:.3g} s",
                                       code="DEADLINE_EXCEEDED") from None
                except RequestError:
                    raise
                except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError,
                        serve.exceptions.BackPressureError) as exc:  # a replica died: try another
                    if session is not None:
                        self._sessions[session] = uuid.uuid4().hex
                    if attempt == RETRIES_ON_REPLICA_FAILURE:
                        raise RequestError(f"no replica could serve the request ({exc})", code="UNAVAILABLE") from exc
                    await asyncio.sleep(0.2 * (attempt + 1))
                except ray.exceptions.RayTaskError as exc:
                    cause = exc.as_instanceof_cause()
                    if isinstance(cause, RequestError):
                        raise RequestError(str(cause), code=cause.code) from None
                    log.error("inference failed on a replica: %s", cause)  # its text is not the client's business
                    raise RequestError("inference failed (logged by the server)", code="INTERNAL") from exc
        finally:
            self._inflight -= 1
        raise AssertionError("unreachable")

    def end_session(self, session: str) -> None:
        self._sessions.pop(session, None)

    async def drain(self, timeout_s: float = 30.0) -> None:
        self._accepting = False
        deadline = time.monotonic() + timeout_s
        while self._inflight and time.monotonic() < deadline:
            await asyncio.sleep(0.05)

    async def readiness(self) -> dict[str, Any]:
        snap = await self.board.snapshot.remote()
        now = time.time()
        replicas = {rid: {"ready": s["ready"] and now - s["time"] < 5.0, "age_s": round(now - s["time"], 2),
                          "queued": s["queued"]} for rid, s in snap.items()}
        # the queues live in the replicas; each posts its length every second, so this is up to a second old
        return {"queued": sum(r["queued"] for r in replicas.values() if r["ready"]), "replicas": replicas}

    async def replica_metrics(self) -> dict[str, bytes]:
        snap = await self.board.snapshot.remote()
        now = time.time()
        return {rid: s["text"] for rid, s in snap.items() if now - s["time"] < 30.0}

    async def close(self) -> None:
        serve.delete(APP_NAME)
        if self.owns_cluster:
            serve.shutdown()
            ray.shutdown()


def deploy(cfg: ServeConfig, plan: ServingPlan) -> tuple[RayServeBackend, ServerMetadata]:
    """Join (or start) Ray, deploy the replicas (each given the plan as it is), wait until each has loaded and
    warmed its model."""
    r = cfg.ray
    ray.init(address=r.address, namespace=NAMESPACE, include_dashboard=False, log_to_driver=False,
             ignore_reinit_error=True)
    board = MetricsBoard.options(name=BOARD_NAME, namespace=NAMESPACE, get_if_exists=True).remote()
    gpus = r.num_gpus_per_replica if r.num_gpus_per_replica is not None else float(plan.device.startswith("cuda"))
    options: dict[str, Any] = {"ray_actor_options": {"num_gpus": gpus, "num_cpus": r.num_cpus_per_replica},
                               "max_ongoing_requests": max(2 * plan.max_batch, 8), "health_check_period_s": 2.0}
    if r.autoscale:
        # Scale on requests waiting or running per replica: one full batch each is the target.
        options["autoscaling_config"] = {"min_replicas": 1, "max_replicas": r.replicas,
                                         "target_ongoing_requests": plan.max_batch, "upscale_delay_s": 5,
                                         "downscale_delay_s": 60}
    else:
        options["num_replicas"] = r.replicas
    handle = serve.run(PolicyReplica.options(**options).bind(plan), name=APP_NAME, route_prefix=None)  # waits for all
    metadata = handle.describe.remote().result(timeout_s=60)
    metadata = dataclasses.replace(metadata, extra={**metadata.extra, "replicas": r.replicas, "backend": "ray-serve"})
    return RayServeBackend(handle, board, r.replicas, owns_cluster=r.address is None), metadata
