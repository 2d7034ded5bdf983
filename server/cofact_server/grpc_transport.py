"""gRPC transport (cofact.v1.Policy): typed tensors in, typed tensors out, standard status codes."""

from __future__ import annotations

import json
import uuid
from typing import Any, AsyncIterator

import grpc

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.tensors import TensorError, from_proto, to_proto
from cofact_server.schema import COFACT_KEY, PROMPT_KEY, RequestError
from cofact_server.service import CofactService


def request_to_observation(request: policy_pb2.InferRequest) -> dict[str, Any]:
    obs: dict[str, Any] = {}
    for key, tensor in request.observation.items():
        try:
            obs[key] = from_proto(tensor, key)
        except TensorError as exc:
            raise RequestError(str(exc)) from exc
    obs[PROMPT_KEY] = request.prompt
    cofact = {name: getattr(request.cofact, name) for name in ("mode", "gamma", "beta", "seed")
              if request.HasField("cofact") and request.cofact.HasField(name)}
    if cofact:
        obs[COFACT_KEY] = cofact
    return obs


def params_to_proto(params: dict[str, Any]) -> policy_pb2.CofactParams:
    return policy_pb2.CofactParams(**{k: v for k, v in params.items() if v is not None})


class PolicyServicer(policy_pb2_grpc.PolicyServicer):
    def __init__(self, service: CofactService):
        self.service = service

    async def _check(self, context: grpc.aio.ServicerContext) -> None:
        headers = dict(context.invocation_metadata() or ())
        if not self.service.authorized(headers.get("authorization")):
            self.service.fail("grpc", "UNAUTHENTICATED")
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong api key")

    async def _infer_one(self, request: policy_pb2.InferRequest, context: grpc.aio.ServicerContext,
                         session: str | None = None) -> policy_pb2.InferResponse:
        try:
            try:
                observation = request_to_observation(request)
            except RequestError as exc:
                self.service.fail("grpc", exc.code)
                raise
            reply = await self.service.infer(observation, "grpc", session)
        except RequestError as exc:
            await context.abort(grpc.StatusCode[exc.code], str(exc))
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
        return await self._infer_one(request, context)

    async def StreamInfer(self, request_iterator, context) -> AsyncIterator[policy_pb2.InferResponse]:  # noqa: N802
        await self._check(context)
        session = uuid.uuid4().hex  # one stream, one replica
        try:
            async for request in request_iterator:
                yield await self._infer_one(request, context, session)
        finally:
            self.service.batcher.end_session(session)

    async def GetMetadata(self, request, context):  # noqa: N802
        await self._check(context)
        if not self.service.ready:
            await context.abort(grpc.StatusCode.UNAVAILABLE, "the model is not ready yet")
        meta = self.service.metadata
        d = meta["defaults"]
        return policy_pb2.Metadata(
            policy_type=meta["policy_type"], action_dim=meta["action_dim"], chunk_size=meta["chunk_size"],
            state_dim=meta["state_dim"], observation_keys={k: str(v) for k, v in meta["observation_keys"].items()},
            defaults=policy_pb2.CofactParams(mode=d["mode"], gamma=d["gamma"], beta=d["beta"]),
            json=json.dumps(meta))


def create_grpc_server(service: CofactService, host: str, port: int) -> tuple[grpc.aio.Server, int]:
    limit = service.limits.max_message_bytes
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", limit),
                                      ("grpc.max_send_message_length", limit)])
    policy_pb2_grpc.add_PolicyServicer_to_server(PolicyServicer(service), server)
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise OSError(f"cannot bind gRPC to {host}:{port}")
    return server, bound
