"""Keeping stalled and surplus connections off the websocket/HTTP port.

uvicorn has no timeout for a request head that never completes, and its concurrency limit does not
cover websocket upgrades; these protocol classes add both. A silent websocket session (idle, or
stuck in a half-sent frame) is closed by the app itself (`http_app.serve_websocket`).
"""

from __future__ import annotations

import asyncio
import itertools
from collections.abc import Callable

from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from cofact_server.serving.config import ConnectionLimits

BUSY_RESPONSE = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\n"
                 b"connection: close\r\ncontent-length: %d\r\n\r\n%s")


class PendingPeers:
    """Connections (or gRPC calls) that have not shown the api key yet (their first request is not complete, or
    did not carry it), counted per peer address and in total: one address holds at most `per_peer` of them, and
    none of the slots of those that have shown it. When all `total` are taken, a newcomer evicts the oldest entry
    of the address holding the most, so unfinished connections held from a few addresses cannot lock a new
    client out; only an address's own share is refused."""

    def __init__(self, per_peer: int, total: int):
        self.per_peer, self.total = per_peer, total
        self._entries: dict[int, tuple[str, Callable[[], None]]] = {}  # by token; insertion order: oldest first
        self._by_peer: dict[str, int] = {}
        self._tokens = itertools.count(1)
        self.evicted = 0

    def admit(self, peer: str, evict: Callable[[], None]) -> int | None:
        """A token for `release`, or None when `peer` already holds its share. `evict` closes the entry (and
        must not call back into this object) if a newcomer needs its slot."""
        if self._by_peer.get(peer, 0) >= self.per_peer:
            return None
        if len(self._entries) >= self.total:
            self._evict_one()
        token = next(self._tokens)
        self._entries[token] = (peer, evict)
        self._by_peer[peer] = self._by_peer.get(peer, 0) + 1
        return token

    def release(self, token: int | None) -> None:
        """The entry has shown the key, or is gone (releasing twice, or an evicted entry, is a no-op)."""
        if token is None or (entry := self._entries.pop(token, None)) is None:
            return
        peer = entry[0]
        if left := self._by_peer[peer] - 1:
            self._by_peer[peer] = left
        else:
            del self._by_peer[peer]

    def _evict_one(self) -> None:
        most = max(self._by_peer.values())
        token, (_, evict) = next((t, e) for t, e in self._entries.items() if self._by_peer[e[0]] == most)
        self.release(token)
        self.evicted += 1
        evict()

    def __len__(self) -> int:
        return len(self._entries)

    def refusal(self, peer: str) -> str:
        return f"too many unfinished requests from {peer} (limit {self.per_peer})"


HEALTH_PROBES = (b"GET /healthz", b"GET /readyz", b"HEAD /healthz", b"HEAD /readyz")
REFUSED_GRACE_S = 1.0  # how long a refused connection may take to show it is a health probe


class GuardedH11Protocol(H11Protocol):
    """HTTP/1.1 that drops a peer whose request head is not complete within handshake_timeout_s, bounds the
    connections that have not shown the api key (`PendingPeers`), answers 503 to connections beyond
    max_connections, and serves /healthz and /readyz whatever the slots.

    A connection is established (holds one of max_connections) only once a request has shown the key; one
    whose first request did not (a probe, a 401) is closed after its answer, and counts against its address
    until then."""

    limits = ConnectionLimits()
    pending = PendingPeers(16, 64)
    refusing: set = set()  # refused connections not closed yet (they hold no slot)
    accepts: Callable[[list[tuple[bytes, bytes]]], bool] = staticmethod(lambda headers: True)  # shows the key?

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer: asyncio.TimerHandle | None = None
        self._upgraded = False
        self._peer = str((transport.get_extra_info("peername") or ("",))[0])
        self._pending: int | None = None  # the PendingPeers token while this connection has not shown the key
        self._trusted = False
        self._probe_only = False  # refused for slots, served as a probe: closed after its answer, key or not
        # Beyond a limit the 503 goes out once the peer has sent its request: closing before reading it
        # would reset the connection under a client still writing, which then never sees the status.
        self._refused: str | None = None
        established = len(self.connections) - 1 - len(self.pending) - len(self.refusing)
        if established >= self.limits.max_connections:
            self._refused = f"too many connections (limit {self.limits.max_connections})"
        elif (token := self.pending.admit(self._peer, self._evicted)) is None:
            self._refused = self.pending.refusal(self._peer)
        else:
            self._pending = token
        if self._refused:
            self.refusing.add(self)
        self._arm_head_timer(min(REFUSED_GRACE_S, self.limits.handshake_timeout_s) if self._refused else None)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            if self.cycle is None and data.startswith(HEALTH_PROBES):  # probes are never refused for slots
                self._refused = None
                self._probe_only = True
            else:
                if not self.transport.is_closing():
                    body = self._refused.encode()
                    self.transport.write(BUSY_RESPONSE % (len(body), body))
                    self.transport.close()
                return
        super().data_received(data)
        if self._upgraded:
            return
        if self._request_in_progress():
            self._cancel_head_timer()
            self._request_head_complete()
        elif self._head_timer is None:  # the first bytes of a further keep-alive request
            self._arm_head_timer()

    def _request_head_complete(self) -> None:
        if self._trusted:
            return
        if not self._probe_only and self.accepts(self.headers):
            self._trusted = True
            self._release_pending()
        else:  # answered, then closed (uvicorn adds "connection: close"): it never becomes established
            self.cycle.keep_alive = False

    def handle_websocket_upgrade(self, event) -> None:
        self._upgraded = True
        self._cancel_head_timer()
        self.refusing.discard(self)  # this protocol object is done with the connection
        if self._trusted or self.accepts(self.headers):
            self._release_pending()
        super().handle_websocket_upgrade(event)
        if self._pending is not None:  # refused by the app at once; counted until its protocol's connection ends
            self.transport.get_protocol().on_connection_lost = self._release_pending

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        self._release_pending()
        self.refusing.discard(self)
        super().connection_lost(exc)

    def _evicted(self) -> None:
        self._pending = None
        self.transport.close()

    def _release_pending(self) -> None:
        self.pending.release(self._pending)
        self._pending = None

    def _request_in_progress(self) -> bool:
        return self.cycle is not None and not self.cycle.response_complete

    def _arm_head_timer(self, timeout_s: float | None = None) -> None:
        self._head_timer = self.loop.call_later(timeout_s or self.limits.handshake_timeout_s, self._head_expired)

    def _cancel_head_timer(self) -> None:
        if getattr(self, "_head_timer", None) is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_expired(self) -> None:
        self._head_timer = None
        if not self._upgraded and not self._request_in_progress():
            self.transport.close()


class InflightBytes:
    """Bytes of frames received in part (or whole but not yet handed to the app), per connection and in total."""

    def __init__(self, budget: int):
        self.budget = budget
        self.total = 0
        self._held: dict[int, int] = {}

    def update(self, conn: int, held: int) -> bool:
        """Record what `conn` holds now; False when all connections together hold more than the budget."""
        self.total += held - self._held.get(conn, 0)
        self._held[conn] = held
        return self.total <= self.budget

    def forget(self, conn: int) -> None:
        self.total -= self._held.pop(conn, 0)


class GuardedWebsocketProtocol(WebSocketsSansIOProtocol):
    """websockets (sans-I/O) that waits at most handshake_timeout_s for the peer's reply to our close, and
    closes (1013) a connection whose partly received frame would take the frames of all connections together
    beyond the in-flight budget. A frame declared longer than the message limit is refused by websockets'
    own max_size (1009) on its header, before its payload is read."""

    limits = ConnectionLimits()
    inflight = InflightBytes(128 << 20)

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.close_timeout = self.limits.handshake_timeout_s
        self.on_connection_lost: Callable[[], None] | None = None  # set by the HTTP protocol it upgraded from

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        held = len(self.conn.reader.buffer) + sum(len(f) for f in self.frames)
        if not self.inflight.update(id(self), held) and not self.transport.is_closing():
            self.inflight.forget(id(self))
            self.conn.reader.buffer.clear()
            self.frames = []
            self.conn.fail(1013, f"the frames in flight exceed the server's {self.inflight.budget} bytes; "
                                 "try again later")
            self.transport.write(b"".join(self.conn.data_to_send()))
            self.transport.close()

    def connection_lost(self, exc: Exception | None) -> None:
        self.inflight.forget(id(self))
        if self.on_connection_lost is not None:
            self.on_connection_lost()
        super().connection_lost(exc)


def guarded_protocols(limits: ConnectionLimits, inflight_bytes: int = 128 << 20,
                      accepts: Callable[[list[tuple[bytes, bytes]]], bool] | None = None,
                      ) -> tuple[type[H11Protocol], type[WebSocketsSansIOProtocol]]:
    """uvicorn's `http` and `ws` protocol classes, bound to these limits. `accepts(headers)`: whether a request's
    headers show the api key (default: every request does, as on a server without one)."""
    http = type("GuardedH11", (GuardedH11Protocol,), {
        "limits": limits, "pending": PendingPeers(limits.max_pending_per_peer, limits.max_pending), "refusing": set(),
        **({"accepts": staticmethod(accepts)} if accepts is not None else {})})
    ws = type("GuardedWebsocket", (GuardedWebsocketProtocol,), {"limits": limits,
                                                                 "inflight": InflightBytes(inflight_bytes)})
    return http, ws
