"""Policy over gRPC (cofact.v1.Policy)."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator
from typing import Any

import grpc
import numpy as np

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.errors import CODES, PolicyError, ServerUnavailableError
from cofact_client.tensors import from_proto, to_proto
from cofact_client.tls import ClientTLS
from cofact_client.websocket_policy import with_cofact

log = logging.getLogger(__name__)


# Reconnect quickly after a restart: grpc's default backoff grows to 120 s, so a channel that saw its
# server go away could take tens of seconds to notice it is back.
RECONNECT_OPTIONS = [("grpc.initial_reconnect_backoff_ms", 100), ("grpc.min_reconnect_backoff_ms", 100),
                     ("grpc.max_reconnect_backoff_ms", 1000)]


def _error(exc: grpc.RpcError) -> PolicyError:
    return CODES.get(exc.code().name, PolicyError)(f"{exc.code().name}: {exc.details()}")


class GrpcPolicy:
    def __init__(self, host: str = "127.0.0.1", port: int = 50051, api_key: str | None = None,
                 connect_timeout_s: float = 60.0, recv_timeout_s: float = 30.0, max_message_mb: float = 16.0,
                 tls: ClientTLS | bool | None = None):
        """`tls`: True (the system's CAs) or a ClientTLS opens a secure channel."""
        self._target = f"{host}:{port}"
        limit = int(max_message_mb * 1024 * 1024)
        options = [("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
                   *RECONNECT_OPTIONS]
        if tls:
            tls = ClientTLS() if tls is True else tls
            self._channel = grpc.secure_channel(self._target, tls.grpc_credentials(), options=options)
        else:
            self._channel = grpc.insecure_channel(self._target, options=options)
        self._wait_for_channel(connect_timeout_s)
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

    def _wait_for_channel(self, timeout_s: float) -> None:
        ready = grpc.channel_ready_future(self._channel)
        first = min(1.0, timeout_s)
        try:
            ready.result(timeout=first)
            return
        except grpc.FutureTimeoutError:
            pass
        log.warning("waiting for the policy server at %s (gRPC)", self._target)
        try:
            ready.result(timeout=max(0.0, timeout_s - first))
        except grpc.FutureTimeoutError:
            self._channel.close()
            raise ServerUnavailableError(f"no gRPC policy server at {self._target} within {timeout_s:g} s") from None

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    def get_server_metadata(self) -> dict[str, Any]:
        """The metadata document as sent (openpi's name); ServerMetadata.from_wire() reads it."""
        return self._metadata

    @staticmethod
    def cofact_params(cofact: dict[str, Any]) -> policy_pb2.CofactParams:
        """The request's cofact map as the proto's CofactParams; `rtc` {prefix_actions, delay, horizon} becomes
        the typed RTCInputs (prefix_actions as a float32 Tensor)."""
        cofact = dict(cofact)
        rtc = cofact.pop("rtc", None)
        params = policy_pb2.CofactParams(**cofact)
        if rtc is not None:
            params.rtc.CopyFrom(policy_pb2.RTCInputs(
                prefix_actions=to_proto(np.asarray(rtc["prefix_actions"], np.float32)), delay=int(rtc["delay"]),
                horizon=int(rtc["horizon"])))
        return params

    @staticmethod
    def request(obs: dict[str, Any], request_id: str = "") -> policy_pb2.InferRequest:
        cofact = obs.get("cofact") or {}
        arrays = {k: to_proto(np.asarray(v)) for k, v in obs.items() if k not in ("prompt", "cofact")}
        return policy_pb2.InferRequest(observation=arrays, prompt=str(obs.get("prompt", "")),
                                       cofact=GrpcPolicy.cofact_params(cofact), request_id=request_id)

    @staticmethod
    def reply(resp: policy_pb2.InferResponse) -> dict[str, Any]:
        """The reply dict for a response with actions; a response carrying `error` raises its PolicyError."""
        if resp.WhichOneof("result") == "error":
            raise CODES.get(resp.error.code, PolicyError)(f"{resp.error.code}: {resp.error.message}")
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

    def stream(self, observations: Iterable[dict[str, Any]], errors: str = "raise",
               **cofact: Any) -> Iterator[dict[str, Any] | PolicyError]:
        """A long-lived StreamInfer session: one item per observation, in order.

        The server answers a refused request (bad input, overload) in its place and keeps the stream
        open. errors="raise" raises that request's PolicyError from the iterator, which ends the
        session; errors="yield" yields the PolicyError instance in the request's place and goes on.
        A transport failure (server gone, missing api key) always raises.
        """
        if errors not in ("raise", "yield"):
            raise ValueError(f"errors must be 'raise' or 'yield', got {errors!r}")
        requests = (self.request(with_cofact(o, cofact), str(i)) for i, o in enumerate(observations))
        responses = self._stub.StreamInfer(requests, metadata=self._call_metadata, wait_for_ready=True)
        try:
            for resp in responses:
                try:
                    yield self.reply(resp)
                except PolicyError as exc:
                    if errors == "raise":
                        raise
                    yield exc
        except grpc.RpcError as exc:
            raise _error(exc) from exc
        finally:
            responses.cancel()  # a no-op once the stream has ended

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> GrpcPolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
