"""gRPC transport (cofact.v1.Policy): typed tensors in, typed tensors out, standard status codes."""

from __future__ import annotations

import asyncio
import json
import logging
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from cofact.v1 import policy_pb2, policy_pb2_grpc
from cofact_client.tensors import TensorError, from_proto, to_proto
from cofact_client.vocabulary import COFACT_FIELDS
from cofact_server.serving.connection_guard import PendingPeers
from cofact_server.serving.errors import StartupError
from cofact_server.serving.listeners import TLSFiles, bind_tcp
from cofact_server.serving.schema import COFACT_KEY, PROMPT_KEY, RequestError
from cofact_server.serving.service import CofactService

log = logging.getLogger(__name__)


def parse_request_bytes(raw: bytes) -> policy_pb2.InferRequest:
    """An InferRequest from its bytes, parsed in the handler (not by gRPC before it), so a message that does
    not parse is one refused request and a stream goes on."""
    try:
        return policy_pb2.InferRequest.FromString(raw)
    except DecodeError as exc:
        raise RequestError(f"cannot parse the InferRequest ({exc}; string fields must be UTF-8)") from None


def request_to_observation(request: policy_pb2.InferRequest) -> dict[str, Any]:
    obs: dict[str, Any] = {}
    for key, tensor in request.observation.items():
        try:
            obs[key] = from_proto(tensor, key)
        except TensorError as exc:
            raise RequestError(str(exc)) from exc
    obs[PROMPT_KEY] = request.prompt
    cofact: dict[str, Any] = {name: getattr(request.cofact, name) for name in COFACT_FIELDS if name != "rtc"
                              and request.HasField("cofact") and request.cofact.HasField(name)}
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


def _peer_address(peer: str) -> str:
    """"ipv4:127.0.0.1:51234" -> "ipv4:127.0.0.1" (the address without the port)."""
    return peer.rsplit(":", 1)[0] if peer.count(":") > 1 else peer


# A call refused before its first message (no key, beyond its address's share) is answered this much later, as
# gRPC core delays its own refusals ("tarpit"): the call keeps its stream meanwhile, so a connection that opens
# such calls as fast as they are refused gets at most STREAMS_PER_CONNECTION refusals a second, not thousands.
REFUSAL_DELAY_S = 1.0


class PolicyServicer(policy_pb2_grpc.PolicyServicer):
    """Every method is served from the call's headers (gRPC would otherwise count a call from its headers but run
    the handler only once its message is complete): a call without the key is refused at once; until its first
    message a call is pending (`PendingPeers`: bounded per peer address and in total, the oldest of the busiest
    address evicted for a newcomer) and must send it within handshake_timeout_s; only then does it take one of
    max_connections call slots."""

    def __init__(self, service: CofactService):
        self.service = service
        conn = service.connections
        self.pending = PendingPeers(conn.max_pending_per_peer, conn.max_pending)  # calls without a message yet
        self.calls = 0  # past their first message, in progress
        service.capacity_checks.append(self._full)

    def _full(self) -> str | None:
        limit = self.service.connections.max_connections
        return f"every gRPC call slot is taken ({self.calls} of {limit})" if self.calls >= limit else None

    @contextmanager
    def _call(self) -> Iterator[None]:
        self.calls += 1
        try:
            yield
        finally:
            self.calls -= 1

    async def _check(self, context: grpc.aio.ServicerContext) -> None:
        try:
            self.service.check_access(context.invocation_metadata() or (), "grpc")
        except RequestError as exc:
            await asyncio.sleep(REFUSAL_DELAY_S)
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, str(exc))

    async def _refuse(self, context: grpc.aio.ServicerContext, message: str) -> None:
        self.service.metrics.request_failure.labels("grpc", "RESOURCE_EXHAUSTED").inc()
        await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, message)

    async def _opened(self, requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> Any:
        """A new call, from its headers to its first message (returned; None when the call ended without one).
        Aborts a call without the key, beyond its address's share of pending calls, evicted for a newcomer,
        silent for handshake_timeout_s, or beyond max_connections."""
        await self._check(context)
        peer = _peer_address(context.peer())
        evicted = asyncio.Event()
        token = self.pending.admit(peer, evicted.set)
        if token is None:
            await asyncio.sleep(REFUSAL_DELAY_S)
            await self._refuse(context, self.pending.refusal(peer))
        wait_s = self.service.connections.handshake_timeout_s
        reading = asyncio.ensure_future(anext(requests, None))
        evicting = asyncio.ensure_future(evicted.wait())
        try:
            await asyncio.wait((reading, evicting), timeout=wait_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self.pending.release(token)
            evicting.cancel()
            if not reading.done():
                reading.cancel()
        if evicted.is_set() and not reading.done():
            await self._refuse(context, f"too many unfinished requests (limit {self.pending.total}); this call "
                                        "had sent no request and was the oldest of its address's")
        if not reading.done():
            await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED,
                                f"no request for {wait_s:g} s after opening the call")
        if full := self._full():
            await self._refuse(context, full)
        return reading.result()

    async def _reply(self, request: policy_pb2.InferRequest | bytes,
                     session: str | None = None) -> policy_pb2.InferResponse:
        """The response for one request (or its bytes), or a RequestError (counted in the metrics)."""
        with self.service.counted("grpc"):
            if isinstance(request, bytes):
                request = parse_request_bytes(request)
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

    async def Infer(self, requests, context):  # noqa: N802  (a unary call, served as a stream of one: see above)
        raw = await self._opened(requests, context)
        if raw is None:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, "the call ended without its InferRequest")
        with self._call():
            try:
                return await self._reply(raw)
            except RequestError as exc:
                await context.abort(grpc.StatusCode[exc.code], str(exc))

    async def StreamInfer(self, requests, context) -> AsyncIterator[policy_pb2.InferResponse]:  # noqa: N802
        """One response per request, in order; a refused request is answered with `error` and the stream goes on.
        After its first request a stream may be silent for idle_timeout_s."""
        raw = await self._opened(requests, context)
        if raw is None:
            return
        session, idle_s = uuid.uuid4().hex, self.service.connections.idle_timeout_s  # one stream, one replica
        with self._call():
            try:
                while True:
                    try:
                        yield await self._reply(raw, session)
                    except RequestError as exc:
                        yield policy_pb2.InferResponse(error=policy_pb2.Error(code=exc.code, message=str(exc)),
                                                       request_id=_request_id(raw))
                    try:
                        raw = await asyncio.wait_for(anext(requests), idle_s)
                    except StopAsyncIteration:
                        return
                    except TimeoutError:
                        await context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, f"no request for {idle_s:g} s")
            finally:
                self.service.end_session(session)

    async def GetMetadata(self, requests, context):  # noqa: N802  (unary, served as a stream of one)
        await self._opened(requests, context)
        with self._call():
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


def _request_id(raw: bytes) -> str:
    try:
        return policy_pb2.InferRequest.FromString(raw).request_id
    except DecodeError:
        return ""


def add_servicer(servicer: PolicyServicer, server: grpc.aio.Server) -> None:
    """policy_pb2_grpc.add_PolicyServicer_to_server, except that every method is a request-streaming handler
    (the wire is the same: a unary call is a stream of one message), so it runs at the call's headers rather
    than once its message is complete; and Infer and StreamInfer take their requests as bytes, parsed in the
    handler (a parse error is then that request's INVALID_ARGUMENT)."""
    response = policy_pb2.InferResponse.SerializeToString
    handlers = {
        "Infer": grpc.stream_unary_rpc_method_handler(servicer.Infer, response_serializer=response),
        "StreamInfer": grpc.stream_stream_rpc_method_handler(servicer.StreamInfer, response_serializer=response),
        "GetMetadata": grpc.stream_unary_rpc_method_handler(
            servicer.GetMetadata, request_deserializer=policy_pb2.MetadataRequest.FromString,
            response_serializer=policy_pb2.Metadata.SerializeToString),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("cofact.v1.Policy", handlers),))
    server.add_registered_method_handlers("cofact.v1.Policy", handlers)


# HTTP/2 streams one connection may have open. gRPC core's default overload protection counts a stream until the
# application has taken it, even once reset, so this also bounds what one connection's HEADERS + RST_STREAM burst
# can put in the server-wide queue of calls not yet taken (beyond 1000 there, gRPC cancels calls at random).
STREAMS_PER_CONNECTION = 100


def server_options(service: CofactService) -> list[tuple[str, int]]:
    limit, conn = service.limits.max_message_bytes, service.connections
    return [("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", limit),
            ("grpc.so_reuseport", 0),  # grpcio's default lets a second server share the port silently
            ("grpc.server_handshake_timeout_ms", int(conn.handshake_timeout_s * 1000)),
            ("grpc.max_connection_idle_ms", int(conn.idle_timeout_s * 1000)),
            ("grpc.max_concurrent_streams", STREAMS_PER_CONNECTION), ("grpc.http.overload_protection", 1)]


def create_grpc_server(service: CofactService, host: str, port: int,
                       tls: TLSFiles | None = None) -> tuple[grpc.aio.Server, int]:
    """A gRPC server bound to host:port (StartupError when the port is taken), not yet started."""
    # no maximum_concurrent_rpcs: it counts a call from its headers, so calls that never send their message
    # would take every slot; the servicer counts calls once they have (see PolicyServicer)
    server = grpc.aio.server(options=server_options(service))
    add_servicer(PolicyServicer(service), server)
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
