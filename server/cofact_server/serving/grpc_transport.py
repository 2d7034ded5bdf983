"""gRPC transport (cofact.v1.Policy): typed tensors in, typed tensors out, standard status codes."""

from __future__ import annotations

import json
import logging
import uuid
from collections.abc import AsyncIterator
from typing import Any

import grpc

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.tensors import TensorError, from_proto, to_proto
from cofact_server.serving.listeners import StartupError, TLSFiles, bind_tcp
from cofact_server.serving.schema import COFACT_KEY, PROMPT_KEY, RequestError
from cofact_server.serving.service import CofactService

log = logging.getLogger(__name__)


def request_to_observation(request: policy_pb2.InferRequest) -> dict[str, Any]:
    obs: dict[str, Any] = {}
    for key, tensor in request.observation.items():
        try:
            obs[key] = from_proto(tensor, key)
        except TensorError as exc:
            raise RequestError(str(exc)) from exc
    obs[PROMPT_KEY] = request.prompt
    cofact: dict[str, Any] = {name: getattr(request.cofact, name) for name in ("mode", "gamma", "beta", "seed")
                              if request.HasField("cofact") and request.cofact.HasField(name)}
    if request.HasField("cofact") and request.cofact.HasField("rtc"):
        rtc = request.cofact.rtc
        try:
            prefix = from_proto(rtc.prefix_actions, "cofact.rtc.prefix_actions")
        except TensorError as exc:
            raise RequestError(str(exc)) from exc
        cofact["rtc"] = {"prefix_actions": prefix, "delay": rtc.delay, "horizon": rtc.horizon}
    if cofact:
        obs[COFACT_KEY] = cofact
    return obs


def params_to_proto(params: dict[str, Any]) -> policy_pb2.CofactParams:
    """The applied mode/gamma/beta/seed (RTC inputs are the caller's own and not echoed)."""
    return policy_pb2.CofactParams(**{k: v for k, v in params.items() if v is not None and k != "rtc"})


class PolicyServicer(policy_pb2_grpc.PolicyServicer):
    def __init__(self, service: CofactService):
        self.service = service

    async def _check(self, context: grpc.aio.ServicerContext) -> None:
        headers = dict(context.invocation_metadata() or ())
        try:
            self.service.check_access(headers.get("authorization"), "grpc")
        except RequestError as exc:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, str(exc))

    async def _reply(self, request: policy_pb2.InferRequest, session: str | None = None) -> policy_pb2.InferResponse:
        """The response for one request, or a RequestError (counted in the metrics)."""
        with self.service.counted("grpc"):
            observation = request_to_observation(request)
        try:
            reply = await self.service.infer(observation, "grpc", session)  # counts its own refusals
        except RequestError:
            raise
        except Exception as exc:  # a bug, not the caller's fault: log it, tell the caller only that it happened
            log.exception("gRPC request failed")
            with self.service.counted("grpc"):
                raise RequestError("internal error (logged by the server)", code="INTERNAL") from exc
        timing = reply["server_timing"]
        return policy_pb2.InferResponse(
            actions=to_proto(reply["actions"]),
            server_timing=policy_pb2.ServerTiming(queue_ms=timing["queue_ms"], infer_ms=timing["infer_ms"],
                                                  total_ms=timing["total_ms"], batch_size=timing["batch_size"]),
            request_id=request.request_id,
            applied=params_to_proto(reply["cofact"]),
        )

    async def Infer(self, request, context):  # noqa: N802
        await self._check(context)
        try:
            return await self._reply(request)
        except RequestError as exc:
            await context.abort(grpc.StatusCode[exc.code], str(exc))

    async def StreamInfer(self, request_iterator, context) -> AsyncIterator[policy_pb2.InferResponse]:  # noqa: N802
        """One response per request, in order; a refused request is answered with `error` and the stream goes on."""
        await self._check(context)
        session = uuid.uuid4().hex  # one stream, one replica
        try:
            async for request in request_iterator:
                try:
                    yield await self._reply(request, session)
                except RequestError as exc:
                    yield policy_pb2.InferResponse(error=policy_pb2.Error(code=exc.code, message=str(exc)),
                                                   request_id=request.request_id)
        finally:
            self.service.end_session(session)

    async def GetMetadata(self, request, context):  # noqa: N802
        await self._check(context)
        try:
            meta = self.service.metadata_wire()
        except RequestError as exc:
            await context.abort(grpc.StatusCode.UNAVAILABLE, str(exc))
        d = meta["defaults"]
        return policy_pb2.Metadata(
            policy_type=meta["policy_type"], action_dim=meta["action_dim"], chunk_size=meta["chunk_size"],
            state_dim=meta["state_dim"], observation_keys={k: str(v) for k, v in meta["observation_keys"].items()},
            defaults=policy_pb2.CofactParams(mode=d["mode"], gamma=d["gamma"], beta=d["beta"]),
            json=json.dumps(meta))


def server_options(service: CofactService) -> list[tuple[str, int]]:
    limit, conn = service.limits.max_message_bytes, service.connections
    return [("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
            ("grpc.so_reuseport", 0),  # grpcio's default lets a second server share the port silently
            ("grpc.server_handshake_timeout_ms", int(conn.handshake_timeout_s * 1000)),
            ("grpc.max_connection_idle_ms", int(conn.idle_timeout_s * 1000))]


def create_grpc_server(service: CofactService, host: str, port: int,
                       tls: TLSFiles | None = None) -> tuple[grpc.aio.Server, int]:
    """A gRPC server bound to host:port (StartupError when the port is taken), not yet started."""
    server = grpc.aio.server(options=server_options(service),
                             maximum_concurrent_rpcs=service.connections.max_connections)
    policy_pb2_grpc.add_PolicyServicer_to_server(PolicyServicer(service), server)
    address = f"{host}:{port}"
    if port:
        bind_tcp(host, port, "gRPC").close()  # a clear StartupError now, rather than grpc's own log line
    try:
        bound = (server.add_secure_port(address, tls.grpc_credentials()) if tls is not None
                 else server.add_insecure_port(address))
    except RuntimeError:  # grpcio raises "Failed to bind" on some versions and returns 0 on others
        bound = 0
    if bound == 0:
        raise StartupError(f"cannot listen for gRPC on {address}: the port is in use (or the address is not local)")
    return server, bound
