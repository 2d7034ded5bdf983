"""Policy over gRPC (cofact.v1.Policy)."""

from __future__ import annotations

import json
import logging
import socket
import ssl
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

import grpc
import numpy as np

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.errors import CODES, OverloadedError, PolicyError, ServerUnavailableError
from cofact_client.tensors import from_proto, to_proto
from cofact_client.tls import ClientTLS
from cofact_client.vocabulary import PARAMETERS
from cofact_client.websocket_policy import with_cofact

log = logging.getLogger(__name__)


# Reconnect quickly after a restart: grpc's default backoff grows to 120 s, so a channel that saw its
# server go away could take tens of seconds to notice it is back.
RECONNECT_OPTIONS = [("grpc.initial_reconnect_backoff_ms", 100), ("grpc.min_reconnect_backoff_ms", 100),
                     ("grpc.max_reconnect_backoff_ms", 1000)]


H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"


def tls_problem(host: str, port: int, tls: ClientTLS | None, timeout_s: float = 3.0) -> str | None:
    """Why a (TLS or plaintext) connection to a listening server would fail, from one probe connection:
    an untrusted or expired certificate, a refused client certificate, plaintext against TLS or the reverse.
    None when it would work, or when nothing listens yet (then the caller waits as usual)."""
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except OSError:
        return None
    with sock:
        if tls is None:
            try:
                sock.sendall(H2_PREFACE)
                reply = sock.recv(16)
            except OSError:
                return None
            # a plaintext gRPC server answers the preface with its SETTINGS frame; a TLS one with an alert or by
            # closing the connection
            if reply == b"" or reply[:2] in (b"\x15\x03", b"\x16\x03"):
                return "the server closed a plaintext connection at once: it speaks TLS; connect with TLS (--tls, --ca)"
            return None
        context = tls.ssl_context()
        context.set_alpn_protocols(["h2"])
        try:
            with context.wrap_socket(sock, server_hostname=host) as secure:
                secure.settimeout(1.0)
                try:  # TLS 1.3 refuses a missing or foreign client certificate only after the handshake
                    secure.sendall(H2_PREFACE)
                    closed = secure.recv(16) == b""
                except TimeoutError:
                    closed = False
                except (ssl.SSLError, ConnectionError):
                    closed = True
                if closed:
                    return ("the server refused this client's certificate after the TLS handshake (it wants one "
                            "signed by its CA: --tls-client-cert, --tls-client-key)")
        except ssl.SSLCertVerificationError as exc:
            return f"the server's certificate is not trusted ({exc.verify_message})"
        except ssl.SSLError as exc:
            return f"TLS handshake failed ({exc.reason or exc}); is this port serving TLS?"
        except OSError:
            return None
    return None


def _raise(exc: PolicyError):
    raise exc


def _error(exc: grpc.RpcError) -> PolicyError:
    if exc.code() == grpc.StatusCode.CANCELLED:  # the server stopped the call: it is shutting down
        return ServerUnavailableError(f"CANCELLED: {exc.details()} (the server is shutting down)")
    return CODES.get(exc.code().name, PolicyError)(f"{exc.code().name}: {exc.details()}")


class GrpcPolicy:
    def __init__(self, host: str = "127.0.0.1", port: int = 50051, api_key: str | None = None,
                 connect_timeout_s: float = 60.0, recv_timeout_s: float = 30.0, max_message_mb: float = 16.0,
                 tls: ClientTLS | bool | None = None):
        """`tls`: True (the system's CAs) or a ClientTLS opens a secure channel."""
        self._target = f"{host}:{port}"
        self._send_limit = limit = int(max_message_mb * 1024 * 1024)
        options = [("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
                   *RECONNECT_OPTIONS]
        if tls:
            tls = ClientTLS() if tls is True else tls
        if problem := tls_problem(host, port, tls or None):  # grpc would only time out: say what failed, at once
            raise ServerUnavailableError(f"gRPC policy server at {self._target}: {problem}")
        if tls:
            self._channel = grpc.secure_channel(self._target, tls.grpc_credentials(), options=options)
        else:
            self._channel = grpc.insecure_channel(self._target, options=options)
        self._wait_for_channel(connect_timeout_s)
        self._connect_timeout_s = connect_timeout_s
        self._state = grpc.ChannelConnectivity.READY
        self._channel.subscribe(self._on_state)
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
        # gRPC refuses a message over the server's limit on its declared length and ends the call with it,
        # so a stream checks each request against the limit itself and refuses it in its place
        self._send_limit = min(self._send_limit, int(self._metadata.get("max_message_bytes") or self._send_limit))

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
        applied = {f: getattr(resp.applied, f) for f in (*PARAMETERS, "seed") if resp.applied.HasField(f)}
        return {"actions": from_proto(resp.actions, "actions"),
                "server_timing": {"queue_ms": t.queue_ms, "infer_ms": t.infer_ms, "total_ms": t.total_ms,
                                  "batch_size": t.batch_size},
                "cofact": applied, "request_id": resp.request_id}

    def _on_state(self, state: grpc.ChannelConnectivity) -> None:
        self._state = state

    def _wait_until_connected(self) -> None:
        """A call waits for a lost server at most connect_timeout_s (--wait-s), not the whole receive timeout."""
        if self._state == grpc.ChannelConnectivity.READY:
            return
        try:
            grpc.channel_ready_future(self._channel).result(timeout=self._connect_timeout_s)
        except grpc.FutureTimeoutError:
            raise ServerUnavailableError(f"no gRPC policy server at {self._target} within "
                                         f"{self._connect_timeout_s:g} s") from None

    def infer(self, obs: dict[str, Any], **cofact: Any) -> dict[str, Any]:
        self._wait_until_connected()
        try:
            # the channel is ready: a server lost from here on fails the call at once (UNAVAILABLE) instead of
            # holding it for the whole receive timeout waiting for a server that is gone
            resp = self._stub.Infer(self.request(with_cofact(obs, cofact)), timeout=self._recv_timeout_s,
                                    metadata=self._call_metadata, wait_for_ready=False)
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.DEADLINE_EXCEEDED and self._state != grpc.ChannelConnectivity.READY:
                raise ServerUnavailableError(f"lost the gRPC policy server at {self._target} during the call (no "
                                             f"reply within {self._recv_timeout_s:g} s)") from exc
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
        order: deque[PolicyError | None] = deque()  # per observation: None (sent) or its error (not sent)

        def requests() -> Iterator[policy_pb2.InferRequest]:
            for i, o in enumerate(observations):
                request = self.request(with_cofact(o, cofact), str(i))
                if (size := request.ByteSize()) > self._send_limit:
                    order.append(OverloadedError(f"RESOURCE_EXHAUSTED: request {i} of {size} bytes exceeds "
                                                        f"the limit of {self._send_limit} bytes (not sent)"))
                    continue
                order.append(None)
                yield request

        def refused_in_front() -> Iterator[PolicyError]:
            while order and order[0] is not None:
                yield order.popleft()

        def answer(item: policy_pb2.InferResponse | PolicyError) -> Iterator[dict[str, Any] | PolicyError]:
            try:
                yield self.reply(item) if isinstance(item, policy_pb2.InferResponse) else _raise(item)
            except PolicyError as exc:
                if errors == "raise":
                    raise
                yield exc

        self._wait_until_connected()
        responses = self._stub.StreamInfer(requests(), metadata=self._call_metadata, wait_for_ready=True)
        try:
            for resp in responses:
                for refused in refused_in_front():
                    yield from answer(refused)
                order.popleft()
                yield from answer(resp)
            for refused in refused_in_front():
                yield from answer(refused)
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
