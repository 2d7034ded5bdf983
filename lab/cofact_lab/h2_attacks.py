"""Hostile HTTP/2 peers for a gRPC port, written with `h2` over a raw socket (no grpc client library, so
nothing on our side behaves better than an attacker would):

- `HeadersOnlyPeer`: one connection opening gRPC calls as HEADERS only, or with a 5-byte message prefix that
  declares more bytes than it ever sends, and holding them open;
- `rapid_reset`: HEADERS + RST_STREAM pairs as fast as one connection can write them (CVE-2023-44487's pattern).

Shared by bench/bench_transport_attacks.py and the transport tests.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import h2.config
import h2.connection
import h2.errors
import h2.events
import h2.exceptions


def grpc_request_headers(authority: str, method: str = "/cofact.v1.Policy/Infer",
                         api_key: str | None = None) -> list[tuple[str, str]]:
    headers = [(":method", "POST"), (":scheme", "http"), (":path", method), (":authority", authority),
               ("content-type", "application/grpc"), ("te", "trailers")]
    if api_key is not None:
        headers.append(("authorization", f"Api-Key {api_key}"))
    return headers


def message_prefix(declared: int) -> bytes:
    """gRPC's length prefix: not compressed, `declared` bytes to follow."""
    return struct.pack("!BI", 0, declared)


class H2Peer:
    """One plaintext HTTP/2 connection; a thread answers the server's SETTINGS and PINGs and records resets."""

    def __init__(self, host: str, port: int, source: str = "127.0.0.1", timeout_s: float = 10.0):
        self.authority = f"{host}:{port}"
        self.sock = socket.create_connection((host, port), timeout=timeout_s, source_address=(source, 0))
        self.conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding="utf-8"))
        self.lock = threading.Lock()
        self.closed = threading.Event()  # the server closed the connection (GOAWAY or EOF)
        self.reset_streams: set[int] = set()
        self.ended_streams: set[int] = set()
        self.goaway: h2.events.ConnectionTerminated | None = None
        with self.lock:
            self.conn.initiate_connection()
            self.sock.sendall(self.conn.data_to_send())
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        self.sock.settimeout(None)
        try:
            while data := self.sock.recv(65536):
                with self.lock:
                    try:
                        events = self.conn.receive_data(data)
                    except h2.exceptions.ProtocolError:
                        break
                    for event in events:
                        if isinstance(event, h2.events.StreamReset):
                            self.reset_streams.add(event.stream_id)
                        elif isinstance(event, h2.events.StreamEnded):
                            self.ended_streams.add(event.stream_id)
                        elif isinstance(event, h2.events.ConnectionTerminated):
                            self.goaway = event
                    if out := self.conn.data_to_send():
                        self.sock.sendall(out)
        except OSError:
            pass
        self.closed.set()

    def open_call(self, method: str = "/cofact.v1.Policy/Infer", declared: int | None = None,
                  sent: bytes = b"", api_key: str | None = None) -> int:
        """A new call's HEADERS (no END_STREAM); with `declared`, a message prefix declaring that many bytes,
        followed by `sent` (fewer). Returns the stream id."""
        with self.lock:
            stream = self.conn.get_next_available_stream_id()
            self.conn.send_headers(stream, grpc_request_headers(self.authority, method, api_key))
            if declared is not None:
                self.conn.send_data(stream, message_prefix(declared) + sent)
            self.sock.sendall(self.conn.data_to_send())
        return stream

    def open_calls(self, n: int, within_s: float = 5.0, **kwargs) -> list[int]:
        """`n` calls as `open_call` opens them; where the server's MAX_CONCURRENT_STREAMS is reached, the next
        waits for one of ours to end (at most `within_s` in all), as a persistent attacker would."""
        out, deadline = [], time.monotonic() + within_s
        while len(out) < n and not self.closed.is_set():
            try:
                out.append(self.open_call(**kwargs))
            except h2.exceptions.TooManyStreamsError:
                if time.monotonic() > deadline:
                    break
                time.sleep(0.005)
            except (OSError, h2.exceptions.H2Error):  # the server closed the connection
                break
        return out

    def live_streams(self) -> int:
        with self.lock:
            return self.conn.open_outbound_streams

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        self._reader.join(5)


def rapid_reset(host: str, port: int, count: int = 20_000, batch: int = 200,
                method: str = "/cofact.v1.Policy/Infer") -> dict:
    """HEADERS then RST_STREAM(CANCEL) for `count` new streams on one connection, written `batch` pairs at a
    time without waiting for anything: the figures of what got through (sent, seconds, connection closed)."""
    peer = H2Peer(host, port)
    sent, t0 = 0, time.monotonic()
    try:
        while sent < count and not peer.closed.is_set():
            with peer.lock:
                try:
                    for _ in range(batch):
                        stream = peer.conn.get_next_available_stream_id()
                        peer.conn.send_headers(stream, grpc_request_headers(peer.authority, method))
                        peer.conn.reset_stream(stream, h2.errors.ErrorCodes.CANCEL)
                        sent += 1
                    peer.sock.sendall(peer.conn.data_to_send())
                except (OSError, h2.exceptions.H2Error):
                    break
    finally:
        took = time.monotonic() - t0
        closed_by_server = peer.closed.wait(0.5)
        peer.close()
    return {"sent": sent, "seconds": took, "closed_by_server": closed_by_server}
