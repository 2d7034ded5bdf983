"""A keyed client's latency while peers without the key attack cofact-serve's ports (loopback, tiny checkpoint).

One keyed server with the default connection limits (--max-connections 256, 16 unfinished connections or gRPC
calls per address, 64 in all, --handshake-timeout-s 10). While each attack runs, on the attacked port, for
--seconds each: a keyed client connected before the attack asks again and again on its connection (`open`), then
a keyed client opens a new connection for every request (`new`; websocket: handshake, metadata, one inference;
gRPC: a new channel, GetMetadata, one Infer). The table gives how many were answered, the first error, and the
median and worst seconds per request (`new`: from connecting to the answer). The attacker runs in its own
process at the lowest CPU priority (`run_niced`). Attacks (each re-opens what the server closes):

- `grpc-headers-only`: 300 gRPC calls opened as HEADERS only, without the key, on one connection;
- `grpc-short-body`: 300 calls whose message declares 1000 bytes and sends 5, without the key, on one connection;
- `http-probes-held`: 300 connections from one address, each sending GET /healthz and staying open;
- `http-half-open`: 4 addresses x 16 connections that never finish their request head;
- `grpc-rapid-reset`: HEADERS + RST_STREAM pairs on one connection, 20,000 a burst, burst after burst.

    python bench/bench_transport_attacks.py [--seconds 6] [--attack grpc-headers-only ...]

Against another tree's server (the same client and attacks): `PYTHONPATH=<tree>/server:... python bench/...`.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import websockets.sync.client
from openpi_client import msgpack_numpy

from cofact_client.grpc_policy import GrpcPolicy  # noqa: E402
from cofact_client.websocket_policy import WebsocketPolicy  # noqa: E402
from cofact_lab.h2_attacks import H2Peer, rapid_reset
from cofact_server.serving.launch import start_server  # noqa: E402

KEY = "bench-key"


def observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
            "prompt": "put the red cube on the plate"}


def new_websocket_request(port: int) -> None:
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", open_timeout=5, max_size=None,
                                        additional_headers={"Authorization": f"Api-Key {KEY}"}) as ws:
        ws.recv(timeout=5)
        ws.send(msgpack_numpy.packb(observation()))
        reply = ws.recv(timeout=5)
        if isinstance(reply, str):
            raise RuntimeError(reply)


def new_grpc_request(port: int) -> None:
    with GrpcPolicy("127.0.0.1", port, api_key=KEY, connect_timeout_s=5, recv_timeout_s=5) as client:
        client.infer(observation())


def measure(request: Callable[[], None], seconds: float) -> dict:
    """Requests one after another for `seconds`."""
    took, errors = [], []
    stop_at = time.monotonic() + seconds
    while time.monotonic() < stop_at:
        t0 = time.monotonic()
        try:
            request()
            took.append(time.monotonic() - t0)
        except Exception as exc:  # noqa: BLE001  (every refusal is a figure here)
            errors.append(f"{type(exc).__name__}: {exc}".splitlines()[0][:90])
            time.sleep(0.05)
    return {"ok": len(took), "failed": len(errors), "first_error": errors[0] if errors else "",
            "median_s": statistics.median(took) if took else float("nan"), "max_s": max(took, default=float("nan"))}


# ------------------------------------------------------------------ attacks: each runs until `stop` is set


def grpc_unfinished_calls(port: int, stop, in_place, **call) -> None:
    peer = H2Peer("127.0.0.1", port, source="127.0.0.9")
    while not stop.is_set():
        if peer.closed.is_set():
            peer.close()
            peer = H2Peer("127.0.0.1", port, source="127.0.0.9")
        peer.open_calls(max(0, 300 - peer.live_streams()), within_s=0.2, **call)
        in_place.set()
        stop.wait(0.05)
    peer.close()


def grpc_headers_only(port: int, stop, in_place) -> None:
    grpc_unfinished_calls(port, stop, in_place)


def grpc_short_body(port: int, stop, in_place) -> None:
    grpc_unfinished_calls(port, stop, in_place, declared=1000, sent=b"x" * 5)


def _open(sock: socket.socket) -> bool:
    """Whether the server has not closed it (anything it sent is read and dropped)."""
    try:
        while select.select([sock], [], [], 0)[0]:
            if not sock.recv(65536):
                return False
        return True
    except OSError:
        return False


def _connect(port: int, source: str, first_bytes: bytes) -> socket.socket | None:
    try:
        sock = socket.create_connection(("127.0.0.1", port), timeout=2, source_address=(source, 0))
        sock.sendall(first_bytes)
        return sock
    except OSError:
        return None


def held_connections(port: int, stop, in_place, sources: list[str], per_source: int, first_bytes: bytes) -> None:
    held: list[socket.socket | None] = [None] * (len(sources) * per_source)
    while not stop.is_set():
        for i, sock in enumerate(held):
            if sock is None or not _open(sock):
                if sock is not None:
                    sock.close()
                held[i] = _connect(port, sources[i // per_source], first_bytes)
        in_place.set()
        stop.wait(0.05)
    for sock in held:
        if sock is not None:
            sock.close()


PROBE = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"


def http_probes_held(port: int, stop, in_place) -> None:
    """One connection after another, each answered before the next opens, kept open (a probe every 3 s)."""
    held: list[socket.socket] = []
    last_again = time.monotonic()
    while not stop.is_set():
        held = [sock for sock in held if _open(sock) or sock.close()]
        while len(held) < 300 and not stop.is_set() and (sock := _connect(port, "127.0.0.9", PROBE)):
            held.append(sock)
            try:
                answer = b""
                while b'{"status":"ok"}' not in answer and (chunk := sock.recv(4096)):
                    answer += chunk
            except OSError:
                pass
        if time.monotonic() - last_again > 3.0:
            for sock in held:
                try:
                    sock.sendall(PROBE)
                except OSError:
                    pass
            last_again = time.monotonic()
        in_place.set()
        stop.wait(0.05)
    for sock in held:
        sock.close()


def http_half_open(port: int, stop, in_place) -> None:
    held_connections(port, stop, in_place, [f"127.0.0.{i}" for i in (11, 12, 13, 14)], 16,
                     b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")


def grpc_rapid_reset(port: int, stop, in_place) -> None:
    in_place.set()
    while not stop.is_set():
        rapid_reset("127.0.0.1", port, count=20_000)


def run_niced(attack: Callable, port: int, stop, in_place) -> None:
    """The attacker in its own process at the lowest priority: on loopback it shares this machine's cores with
    the server, which a remote attacker would not; its Python loop neither holds this client's GIL."""
    os.nice(19)
    attack(port, stop, in_place)


ATTACKS = {"grpc-headers-only": (grpc_headers_only, "grpc"), "grpc-short-body": (grpc_short_body, "grpc"),
           "http-probes-held": (http_probes_held, "ws"), "http-half-open": (http_half_open, "ws"),
           "grpc-rapid-reset": (grpc_rapid_reset, "grpc")}


def under_attack(server, name: str, seconds: float) -> list[tuple]:
    """Rows (attack, transport, open/new, figures) for one attack (`none`: both transports, no attack)."""
    new_connection = {"ws": lambda: new_websocket_request(server.port),
                      "grpc": lambda: new_grpc_request(server.grpc_port)}
    rows = []
    # keyed clients connected before the attack, each asking again and again on its one connection
    with WebsocketPolicy("127.0.0.1", server.port, api_key=KEY, recv_timeout_s=5) as ws, \
            GrpcPolicy("127.0.0.1", server.grpc_port, api_key=KEY, recv_timeout_s=5) as grpc_client:
        open_connection = {"ws": lambda: ws.infer(observation()), "grpc": lambda: grpc_client.infer(observation())}
        if name == "none":
            for transport in ("ws", "grpc"):
                rows.append((name, transport, "open", measure(open_connection[transport], seconds)))
                rows.append((name, transport, "new", measure(new_connection[transport], seconds)))
            return rows
        attack, attacked = ATTACKS[name]
        spawn = multiprocessing.get_context("spawn")  # not fork: this process runs gRPC's threads
        stop, in_place = spawn.Event(), spawn.Event()  # in place: the attacker has done its first round
        attacker = spawn.Process(target=run_niced, args=(
            attack, server.port if attacked == "ws" else server.grpc_port, stop, in_place), daemon=True)
        attacker.start()
        try:
            in_place.wait(60)
            time.sleep(1.0)
            rows.append((name, attacked, "open", measure(open_connection[attacked], seconds)))
            rows.append((name, attacked, "new", measure(new_connection[attacked], seconds)))
        finally:
            stop.set()
            attacker.join(30)
            if attacker.is_alive():
                attacker.kill()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0, help="keyed requests per attack and transport")
    parser.add_argument("--attack", nargs="*", choices=sorted(ATTACKS), default=list(ATTACKS))
    args = parser.parse_args()
    import cofact_server

    print(f"server code: {Path(cofact_server.__file__).resolve().parents[2]}")
    rows = []
    for name in ["none", *args.attack]:  # a fresh server for each, so no attack leaves anything to the next
        with tempfile.TemporaryFile("w+") as log:
            server = start_server("--threads", "1", "--device", "cpu", "--api-key", KEY, stdout=log,
                                  stderr=subprocess.STDOUT)
            try:
                server.wait_ready(300)
                rows += under_attack(server, name, args.seconds)
            except RuntimeError:
                log.seek(0)
                sys.exit(f"cofact-serve failed ({name}):\n{log.read()[-3000:]}")
            finally:
                server.stop()
    print(f"\n{'attack':<18} {'client':<5} {'conn':<4} {'answered':>8} {'failed':>6} {'median s':>8} {'max s':>6}"
          "  first error")
    for name, transport, conn, r in rows:
        print(f"{name:<18} {transport:<5} {conn:<4} {r['ok']:>8} {r['failed']:>6} {r['median_s']:>8.3f} "
              f"{r['max_s']:>6.3f}  {r['first_error']}")


if __name__ == "__main__":
    main()
