"""Policy over websocket, speaking openpi's remote-policy protocol (works against openpi servers too)."""

from __future__ import annotations

import logging
import ssl
import time
from typing import Any

import websockets.sync.client
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from cofact_client import codec
from cofact_client.errors import (
    DeadlineExceededError,
    OverloadedError,
    ServerUnavailableError,
    UnauthenticatedError,
    error_from_text,
)
from cofact_client.tls import ClientTLS

log = logging.getLogger(__name__)


def with_cofact(obs: dict[str, Any], cofact: dict[str, Any]) -> dict[str, Any]:
    """The observation with per-call CofactVLA overrides merged under its "cofact" key."""
    overrides = {k: v for k, v in cofact.items() if v is not None}
    if not overrides:
        return obs
    return {**obs, "cofact": {**(obs.get("cofact") or {}), **overrides}}


class WebsocketPolicy:
    def __init__(self, host: str = "127.0.0.1", port: int | None = 8000, api_key: str | None = None,
                 connect_timeout_s: float = 60.0, recv_timeout_s: float = 30.0, reconnect: bool = True,
                 tls: ClientTLS | bool | None = None):
        """`tls`: True (the system's CAs) or a ClientTLS connects with wss://; so does a "wss://" host."""
        if tls is True or (tls is None and host.startswith("wss://")):
            tls = ClientTLS()
        self._ssl = tls.ssl_context() if tls else None
        self._uri = host if host.startswith("ws") else f"{'wss' if self._ssl else 'ws'}://{host}"
        if port is not None:
            self._uri += f":{port}"
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._connect_timeout_s = connect_timeout_s
        self._recv_timeout_s = recv_timeout_s
        self._reconnect = reconnect
        self._ws: websockets.sync.client.ClientConnection | None = None
        self._metadata: dict[str, Any] = {}
        self._closes = 0  # close() calls: a call in flight when its owner closes the policy must not reconnect
        self._connect()

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    def get_server_metadata(self) -> dict[str, Any]:
        """The metadata document as sent (openpi's name); ServerMetadata.from_wire() reads it."""
        return self._metadata

    def _connect(self) -> None:
        """Connect, waiting for the server with exponential backoff up to connect_timeout_s."""
        deadline = time.monotonic() + self._connect_timeout_s
        delay, last, said = 0.05, None, False
        while True:
            try:
                ws = websockets.sync.client.connect(self._uri, compression=None, max_size=None,
                                                    additional_headers=self._headers, legacy=True, ssl=self._ssl,
                                                    open_timeout=max(1.0, min(10.0, deadline - time.monotonic())))
                self._metadata = codec.unpackb(ws.recv(timeout=self._recv_timeout_s))
                self._ws = ws
                return
            except InvalidStatus as exc:
                if exc.response.status_code == 401:
                    raise UnauthenticatedError(f"{self._uri}: missing or wrong api key") from exc
                last = exc
            except ssl.SSLCertVerificationError as exc:  # waiting would not change the certificate
                raise ServerUnavailableError(f"{self._uri}: the server's certificate is not trusted "
                                             f"({exc.verify_message})") from None
            except (OSError, InvalidHandshake, ConnectionClosed, TimeoutError) as exc:
                last = exc
            if time.monotonic() + delay > deadline:
                raise ServerUnavailableError(f"no policy server at {self._uri} within {self._connect_timeout_s:g} s "
                                             f"(last error: {last})")
            # said once at the default level, so a client that waits for a starting server is not silent
            log.log(logging.INFO if said else logging.WARNING, "waiting for the policy server at %s (%s)",
                    self._uri, last)
            said = True
            time.sleep(delay)
            delay = min(delay * 2, 2.0)

    def infer(self, obs: dict[str, Any], **cofact: Any) -> dict[str, Any]:
        data = codec.packb(with_cofact(obs, cofact))
        limit = int((self._metadata or {}).get("max_message_bytes") or 0)
        if limit and len(data) > limit:  # the server would refuse it on its length and close the session
            raise OverloadedError(f"RESOURCE_EXHAUSTED: message of {len(data)} bytes exceeds the server's limit of "
                                  f"{limit} bytes (not sent)")
        closes = self._closes
        for attempt in (0, 1):
            if self._ws is None:
                self._connect()
            try:
                self._ws.send(data)
                reply = self._ws.recv(timeout=self._recv_timeout_s)
            except TimeoutError:
                # a late reply must never be read as the answer to the next request
                self._drop()
                raise DeadlineExceededError(f"no reply from {self._uri} within {self._recv_timeout_s:g} s; "
                                    "session closed") from None
            except ConnectionClosed as exc:
                self._drop()
                if not self._reconnect or attempt or self._closes != closes:
                    raise ServerUnavailableError(f"connection to {self._uri} closed ({exc})") from exc
                log.warning("connection to %s dropped (%s); reconnecting", self._uri, exc)
                continue
            if isinstance(reply, str):
                raise error_from_text(reply)
            return codec.unpackb(reply)
        raise AssertionError("unreachable")

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001  (closing a broken socket)
                pass
        self._ws = None

    def close(self) -> None:
        self._closes += 1
        self._drop()

    def __enter__(self) -> WebsocketPolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
