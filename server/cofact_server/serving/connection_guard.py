"""Keeping stalled and surplus connections off the websocket/HTTP port.

uvicorn has no timeout for a request head that never completes, and its concurrency limit does not
cover websocket upgrades; these protocol classes add both. A silent websocket session (idle, or
stuck in a half-sent frame) is closed by the app itself (`http_app.serve_websocket`).
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from cofact_server.serving.config import ConnectionLimits

BUSY_RESPONSE = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\n"
                 b"connection: close\r\ncontent-length: %d\r\n\r\n%s")


class GuardedH11Protocol(H11Protocol):
    """HTTP/1.1 that drops a peer whose request head is not complete within handshake_timeout_s
    and answers 503 to connections beyond max_connections."""

    limits = ConnectionLimits()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer: asyncio.TimerHandle | None = None
        self._upgraded = False
        # Beyond the limit the 503 goes out once the peer has sent its request: closing before reading it
        # would reset the connection under a client still writing, which then never sees the status.
        self._refused = len(self.connections) > self.limits.max_connections
        self._arm_head_timer()

    def data_received(self, data: bytes) -> None:
        if self._refused:
            if not self.transport.is_closing():
                body = f"too many connections (limit {self.limits.max_connections})".encode()
                self.transport.write(BUSY_RESPONSE % (len(body), body))
                self.transport.close()
            return
        super().data_received(data)
        if self._upgraded or self._request_in_progress():
            self._cancel_head_timer()
        elif self._head_timer is None:  # the first bytes of a further keep-alive request
            self._arm_head_timer()

    def handle_websocket_upgrade(self, event) -> None:
        self._upgraded = True
        self._cancel_head_timer()
        super().handle_websocket_upgrade(event)

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _request_in_progress(self) -> bool:
        return self.cycle is not None and not self.cycle.response_complete

    def _arm_head_timer(self) -> None:
        self._head_timer = self.loop.call_later(self.limits.handshake_timeout_s, self._head_expired)

    def _cancel_head_timer(self) -> None:
        if getattr(self, "_head_timer", None) is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_expired(self) -> None:
        self._head_timer = None
        if not self._upgraded and not self._request_in_progress():
            self.transport.close()


class GuardedWebsocketProtocol(WebSocketsSansIOProtocol):
    """websockets (sans-I/O) that waits at most handshake_timeout_s for the peer's reply to our close."""

    limits = ConnectionLimits()

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.close_timeout = self.limits.handshake_timeout_s


def guarded_protocols(limits: ConnectionLimits) -> tuple[type[H11Protocol], type[WebSocketsSansIOProtocol]]:
    """uvicorn's `http` and `ws` protocol classes, bound to these limits."""
    http = type("GuardedH11", (GuardedH11Protocol,), {"limits": limits})
    ws = type("GuardedWebsocket", (GuardedWebsocketProtocol,), {"limits": limits})
    return http, ws
