"""Policy over gRPC (cofact.v1.Policy)."""

from __future__ import annotations

import json
from typing import Any

import grpc
import numpy as np

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.errors import CODES, PolicyError, ServerUnavailableError
from cofact_client.tensors import from_proto, to_proto
from cofact_client.websocket_policy import with_cofact


def _error(exc: grpc.RpcError) -> PolicyError:
    return CODES.get(exc.code().name, PolicyError)(f"{exc.code().name}: {exc.details()}")


class GrpcPolicy:
    def __init__(self, host: str = "127.0.0.1", port: int = 50051, api_key: str | None = None,
                 connect_timeout_s: float = 60.0, recv_timeout_s: float = 30.0, max_message_mb: float = 16.0):
        self._target = f"{host}:{port}"
        limit = int(max_message_mb * 1024 * 1024)
        self._channel = grpc.insecure_channel(self._target, options=[("grpc.max_receive_message_length", limit),
                                                                     ("grpc.max_send_message_length", limit)])
        try:
            grpc.channel_ready_future(self._channel).result(timeout=connect_timeout_s)
        except grpc.FutureTimeoutError:
            self._channel.close()
            raise ServerUnavailableError(f"no gRPC policy server at {self._target} within {connect_timeout_s:g} s") from None
        self._stub = policy_pb2_grpc.PolicyStub(self._channel)
        self._call_metadata = (("authorization", f"Api-Key {api_key}"),) if api_key else ()
        self._recv_timeout_s = recv_timeout_s
        try:
            meta = self._stub.GetMetadata(policy_pb2.MetadataRequest(), timeout=recv_timeout_s,
                                          metadata=self._call_metadata, wait_for_ready=True)
        except grpc.RpcError as exc:
            self._channel.close()
            raise _error(exc) from exc
        self._metadata = json.loads(meta.json)

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    @staticmethod
    def request(obs: dict[str, Any], request_id: str = "") -> policy_pb2.InferRequest:
        cofact = obs.get("cofact") or {}
        arrays = {k: to_proto(np.asarray(v)) for k, v in obs.items() if k not in ("prompt", "cofact")}
        return policy_pb2.InferRequest(observation=arrays, prompt=str(obs.get("prompt", "")),
                                       cofact=policy_pb2.CofactParams(**cofact), request_id=request_id)

    @staticmethod
    def reply(resp: policy_pb2.InferResponse) -> dict[str, Any]:
        t = resp.server_timing
        applied = {f: getattr(resp.applied, f) for f in ("mode", "gamma", "beta", "seed") if resp.applied.HasField(f)}
        return {"actions": from_proto(resp.actions, "actions"),
                "server_timing": {"queue_ms": t.queue_ms, "infer_ms": t.infer_ms, "total_ms": t.total_ms,
                                  "batch_size": t.batch_size},
                "cofact": applied, "request_id": resp.request_id}

    def infer(self, obs: dict[str, Any], **cofact: Any) -> dict[str, Any]:
        try:
            resp = self._stub.Infer(self.request(with_cofact(obs, cofact)), timeout=self._recv_timeout_s,
                                    metadata=self._call_metadata, wait_for_ready=True)
        except grpc.RpcError as exc:
            raise _error(exc) from exc
        return self.reply(resp)

    def stream(self, observations, **cofact: Any):
        """A long-lived StreamInfer session: yields one reply per observation, in order."""
        requests = (self.request(with_cofact(o, cofact), str(i)) for i, o in enumerate(observations))
        try:
            for resp in self._stub.StreamInfer(requests, metadata=self._call_metadata, wait_for_ready=True):
                yield self.reply(resp)
        except grpc.RpcError as exc:
            raise _error(exc) from exc

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "GrpcPolicy":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
