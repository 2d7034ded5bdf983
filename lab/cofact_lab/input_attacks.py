"""What hostile inputs cost everyone else, on a real cofact-serve on loopback (tiny checkpoint, one torch thread).

Two scenarios, each measured quiet and under attack in the same run:
- lists: two keyed websocket connections send, back to back, `observation/state` as a msgpack list of
  8 million one-byte integers (8 MB frames). Printed: a keyed client's median and p90 latency and /healthz's.
- bytes: the same state as an ndarray (8 MB of bytes): the cost of any frame that size, for comparison.
- aspect: two clients send a 4096 x 8 image (each side within the per-side limit, but it resizes to a zero side),
  each at most --aspect-rate times a second, while four keyed clients send good requests.
  Printed: the good clients' throughput, and how many tracebacks the server logged.

    python bench/bench_input_attacks.py [--seconds 8] [--scenario lists|bytes|aspect|all]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import threading
import time
import urllib.request

import numpy as np
import websockets.sync.client

from cofact_client import codec
from cofact_client.websocket_policy import WebsocketPolicy
from cofact_lab.serve_load import observation
from cofact_server.serving.launch import start_server

KEY = "bench-key"


def list_frame() -> bytes:
    return codec.packb({**observation(0), "observation/state": [1] * 8_000_000})


def bytes_frame() -> bytes:
    """list_frame with its state as an ndarray (8 MB of bytes), refused on its shape as that one is: what receiving
    and refusing any frame that size costs."""
    return codec.packb({**observation(0), "observation/state": np.ones(8_000_000, np.uint8)})


def aspect_frame() -> bytes:
    return codec.packb({**observation(0), "observation/image": np.zeros((4096, 8, 3), np.uint8)})


def attacker(port: int, frame: bytes, stop: threading.Event, sent: list, rate: float | None = None) -> None:
    """Sends `frame` again as soon as the server answers the last one (at most `rate` frames a second)."""
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None,
                                        additional_headers={"Authorization": f"Api-Key {KEY}"}) as ws:
        ws.recv(timeout=30)  # metadata
        while not stop.is_set():
            t0 = time.monotonic()
            ws.send(frame)
            ws.recv(timeout=120)
            sent.append(1)
            if rate:
                time.sleep(max(0.0, 1.0 / rate - (time.monotonic() - t0)))


def keyed_clients(port: int, clients: int, seconds: float) -> list[float]:
    latencies: list[float] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def one(i: int) -> None:
        with WebsocketPolicy("127.0.0.1", port, api_key=KEY, recv_timeout_s=120) as policy:
            obs = observation(i + 1)
            while time.monotonic() < stop_at:
                t0 = time.monotonic()
                policy.infer(obs, seed=i)
                with lock:
                    latencies.append(time.monotonic() - t0)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies


def healthz_prober(port: int, stop: threading.Event, out: list[float]) -> None:
    while not stop.is_set():
        t0 = time.monotonic()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=60) as r:
            r.read()
        out.append(time.monotonic() - t0)
        time.sleep(0.05)


def measure(port: int, frame: bytes | None, clients: int, seconds: float, rate: float | None = None) -> dict:
    stop, sent, health = threading.Event(), [], []
    attackers = [threading.Thread(target=attacker, args=(port, frame, stop, sent, rate), daemon=True)
                 for _ in range(2 if frame is not None else 0)]
    prober = threading.Thread(target=healthz_prober, args=(port, stop, health), daemon=True)
    for t in attackers:
        t.start()
    time.sleep(1.0 if attackers else 0.0)  # the attack is under way before the clients start
    prober.start()
    latencies = keyed_clients(port, clients, seconds)
    stop.set()
    for t in [*attackers, prober]:
        t.join(timeout=120)
    return {"median_ms": 1e3 * statistics.median(latencies), "p90_ms": 1e3 * np.percentile(latencies, 90),
            "throughput": len(latencies) / seconds, "healthz_median_ms": 1e3 * statistics.median(health),
            "healthz_max_ms": 1e3 * max(health), "attack_frames": len(sent)}


def run_scenario(name: str, frame: bytes, clients: int, seconds: float, rate: float | None = None) -> None:
    with tempfile.NamedTemporaryFile("w+", suffix=".log") as log:
        server = start_server("--ckpt", "tiny", "--device", "cpu", "--threads", "1", "--api-key", KEY,
                              stdout=log, stderr=subprocess.STDOUT).wait_ready(300)
        try:
            quiet = measure(server.port, None, clients, seconds)
            log.seek(0, os.SEEK_END)
            before = log.tell()
            attacked = measure(server.port, frame, clients, seconds, rate)
        finally:
            server.stop()
        log.seek(before)
        tracebacks = log.read().count("Traceback")
    pace = f", each at most {rate:g} frames/s" if rate else ", back to back"
    print(f"{name}: {clients} keyed client(s), {seconds:g} s each, two attackers ({len(frame) / 1e6:.1f} MB frames"
          f"{pace})")
    for label, m in (("quiet", quiet), ("attacked", attacked)):
        print(f"  {label:<9} client median {m['median_ms']:7.1f} ms  p90 {m['p90_ms']:7.1f} ms  "
              f"throughput {m['throughput']:5.1f} req/s  /healthz median {m['healthz_median_ms']:6.1f} ms  "
              f"max {m['healthz_max_ms']:6.1f} ms  attack frames answered {m['attack_frames']}")
    print(f"  ratios under attack: median latency x{attacked['median_ms'] / quiet['median_ms']:.2f}, throughput "
          f"x{attacked['throughput'] / quiet['throughput']:.2f}, /healthz median "
          f"x{attacked['healthz_median_ms'] / quiet['healthz_median_ms']:.2f}; server tracebacks while attacked: "
          f"{tracebacks}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--aspect-rate", type=float, default=5.0,
                   help="frames a second each bad-image client sends at most (a client at a control rate; 0: back "
                        "to back, when the refusals themselves flood a 2-core machine)")
    p.add_argument("--scenario", choices=("lists", "bytes", "aspect", "all"), default="all")
    args = p.parse_args()
    print(f"torch threads 1, pid {os.getpid()}, {os.cpu_count()} cores")
    if args.scenario in ("lists", "all"):
        run_scenario("lists", list_frame(), 1, args.seconds)
    if args.scenario in ("bytes", "all"):
        run_scenario("bytes", bytes_frame(), 1, args.seconds)
    if args.scenario in ("aspect", "all"):
        run_scenario("aspect", aspect_frame(), 4, args.seconds, args.aspect_rate)


if __name__ == "__main__":
    main()
