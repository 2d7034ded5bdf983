"""Load generator for cofact-serve on loopback: batching (--max-batch 16) against serial (--max-batch 1).

For 1, 4, 8 and 16 concurrent clients sending LIBERO-shaped observations (two 224x224x3 uint8
images, 8-dim state, prompt), prints throughput, p50/p99 latency and mean batch size for both
servers, measured in the same run, then the transport overhead at batch 1 (websocket and gRPC
round trip minus the in-process model call), and the batched server's throughput at
--fraction-clients (8) as a fraction of the in-process batch of that size (predict on the same
checkpoint in this process: the batching limit). Writes JSON and a PNG to --out.

    python bench/bench_serve.py [--device cuda] [--threads 1] [--seconds 6]
    python bench/bench_serve.py --fraction-only     # just the server at 8 clients against in-process batch 8
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cofact_client.grpc_policy import GrpcPolicy
from cofact_client.websocket_policy import WebsocketPolicy
from cofact_server.serving.launch import LocalServer, start_server


def observation(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
            "prompt": "put the red cube on the plate"}


def start_bench_server(max_batch: int, args, replicas: int | None = None) -> LocalServer:
    """A cofact-serve child process for this benchmark, ready."""
    extra = ["--max-batch", str(max_batch), "--max-wait-ms", str(args.max_wait_ms), "--device", args.device,
             "--threads", str(args.threads), "--max-queue", "1024"]
    if args.ckpt:
        extra += ["--ckpt", args.ckpt]
    if replicas:
        extra += ["--ray", "--replicas", str(replicas), "--num-cpus-per-replica", "0.5"]
    return start_server(*extra, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).wait_ready(300)


def default_request(i: int) -> tuple[dict, dict]:
    """Client i's request in this benchmark: a LIBERO-shaped observation of its own and its own noise seed."""
    return observation(i), {"seed": i}


def closed_loop(port: int, clients: int, seconds: float, request: Callable[[int], tuple[dict, dict]] = default_request,
                warmup_s: float = 1.0, recv_timeout_s: float = 30.0) -> dict:
    """Closed loop: each client sends, waits for its reply, sends again, for `seconds` after `warmup_s` (replies
    before that are not counted). Client i sends request(i): its observation and its `infer` keyword arguments
    (mode, gamma, beta, seed). Throughput, p50/p99 latency and the mean batch size the server reported."""
    latencies: list[float] = []
    batch_sizes: list[int] = []
    lock = threading.Lock()
    start_at = time.monotonic() + warmup_s
    stop_at = start_at + seconds
    errors: list[Exception] = []

    def client(i: int) -> None:
        try:
            obs, params = request(i)
            with WebsocketPolicy("127.0.0.1", port, recv_timeout_s=recv_timeout_s) as policy:
                while True:
                    t0 = time.monotonic()
                    if t0 >= stop_at:
                        return
                    reply = policy.infer(obs, **params)
                    t1 = time.monotonic()
                    if t0 >= start_at:
                        with lock:
                            latencies.append(t1 - t0)
                            batch_sizes.append(reply["server_timing"]["batch_size"])
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise RuntimeError(f"{len(errors)} client(s) failed: {errors[0]}")
    lat = np.array(latencies)
    return {"clients": clients, "requests": len(lat), "throughput_rps": len(lat) / seconds,
            "p50_ms": float(np.percentile(lat, 50) * 1e3), "p99_ms": float(np.percentile(lat, 99) * 1e3),
            "mean_batch": float(np.mean(batch_sizes))}


def local_engine(args):
    import torch

    from cofact_server.model.checkpoints.loading import load_policy
    from cofact_server.model.engine.cofact_pi05 import CofactPI05

    torch.set_num_threads(args.threads)
    return CofactPI05(load_policy(args.ckpt, device=args.device))


def engine_observation(obs: dict) -> dict:
    return {"observation.images.image": obs["observation/image"],
            "observation.images.wrist_image": obs["observation/wrist_image"],
            "observation.state": obs["observation/state"], "task": obs["prompt"]}


def in_process_throughput(engine, batch: int, seconds: float) -> dict:
    """Requests/s of engine.predict on batches of `batch` (the server's default parameters, each request its seed),
    looped for `seconds` after one warm-up call: what batching can at best give on this machine."""
    from cofact_server.model.params import CofactParams

    obs = [engine_observation(observation(i)) for i in range(batch)]
    params = [CofactParams(seed=i) for i in range(batch)]  # the server's defaults: opg, gamma 2, beta 0.15
    engine.predict(obs, params)
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        engine.predict(obs, params)
        calls += 1
    elapsed = time.perf_counter() - t0
    return {"batch": batch, "calls": calls, "throughput_rps": calls * batch / elapsed,
            "batch_ms": elapsed / calls * 1e3}


def server_fraction(args, server=None) -> dict:
    """The batched server's throughput at --fraction-clients over the in-process batch of that size, one run."""
    n = args.fraction_clients
    own = server is None
    server = start_bench_server(16, args) if own else server
    try:
        served = closed_loop(server.port, n, args.seconds)
    finally:
        if own:
            server.stop()
    local = in_process_throughput(local_engine(args), n, args.seconds)
    fraction = served["throughput_rps"] / local["throughput_rps"]
    print(f"server at {n} clients: {served['throughput_rps']:.2f} req/s (mean batch {served['mean_batch']:.2f}) = "
          f"{fraction:.1%} of in-process batch {n}: {local['throughput_rps']:.2f} req/s "
          f"({local['batch_ms']:.1f} ms per batch)  [target >= 85%]", flush=True)
    return {"clients": n, "server": served, "in_process": local, "fraction": fraction}


def transport_overhead(server: LocalServer, args, repeats: int) -> dict:
    """Round trip at batch 1 minus the model call made in this process on the same checkpoint."""
    from cofact_server.model.params import CofactParams

    engine = local_engine(args)
    obs = observation(0)
    local_obs = engine_observation(obs)
    params = [CofactParams(seed=0)]

    wire = {"ws": [], "grpc": []}  # per call: round trip minus the server's own time for it

    def median_of(fn, transport: str | None = None) -> float:
        fn()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            reply = fn()
            ts.append(time.perf_counter() - t0)
            if transport:
                wire[transport].append(ts[-1] - reply["server_timing"]["total_ms"] / 1e3)
        return statistics.median(ts)

    # interleave so that drift in machine load hits all three alike
    local, ws_rtt, grpc_rtt = [], [], []
    with WebsocketPolicy("127.0.0.1", server.port) as ws, GrpcPolicy("127.0.0.1", server.grpc_port) as gp:
        for _ in range(3):
            local.append(median_of(lambda: engine.predict([local_obs], params)))
            ws_rtt.append(median_of(lambda: ws.infer(obs, seed=0), "ws"))
            grpc_rtt.append(median_of(lambda: gp.infer(obs, seed=0), "grpc"))
    m = statistics.median(local)
    return {"in_process_ms": m * 1e3, "ws_rtt_ms": statistics.median(ws_rtt) * 1e3,
            "grpc_rtt_ms": statistics.median(grpc_rtt) * 1e3,
            "ws_overhead_ms": (statistics.median(ws_rtt) - m) * 1e3,
            "grpc_overhead_ms": (statistics.median(grpc_rtt) - m) * 1e3,
            "ws_wire_ms": statistics.median(wire["ws"]) * 1e3, "grpc_wire_ms": statistics.median(wire["grpc"]) * 1e3}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads of the server (and of the in-process call)")
    parser.add_argument("--clients", default="1,4,8,16")
    parser.add_argument("--seconds", type=float, default=6.0, help="measured seconds per point")
    parser.add_argument("--max-wait-ms", type=float, default=5.0)
    parser.add_argument("--overhead-repeats", type=int, default=15)
    parser.add_argument("--ray-replicas", action="store_true",
                        help="instead: 2 Ray Serve replicas against 1 (both --max-batch 16) at --clients")
    parser.add_argument("--fraction-clients", type=int, default=8,
                        help="clients at which the server is compared with the in-process batch of that size")
    parser.add_argument("--fraction-only", action="store_true", help="only that comparison")
    parser.add_argument("--out", type=Path, default=Path("bench/results"))
    args = parser.parse_args(argv)
    if args.ray_replicas:
        return compare_replicas(args)
    if args.fraction_only:
        import torch

        print(f"cofact-serve against in-process batching: device {args.device}, torch threads {args.threads} "
              f"(machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f})", flush=True)
        fraction = server_fraction(args)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "bench_serve_fraction.json").write_text(json.dumps(
            {"device": args.device, "threads": args.threads, "torch": torch.__version__, **fraction}, indent=2))
        return None
    counts = [int(c) for c in args.clients.split(",")]
    print(f"cofact-serve load test: device {args.device}, server torch threads {args.threads}, "
          f"{args.seconds:g} s per point, clients {counts}", flush=True)
    results: dict[str, list[dict]] = {}
    overhead = fraction = None
    for max_batch in (16, 1):
        server = start_bench_server(max_batch, args)
        try:
            results[str(max_batch)] = []
            for n in counts:
                row = closed_loop(server.port, n, args.seconds)
                results[str(max_batch)].append(row)
                print(f"  max-batch {max_batch:>2} | {n:>2} clients | {row['throughput_rps']:6.2f} req/s | "
                      f"p50 {row['p50_ms']:7.1f} ms | p99 {row['p99_ms']:7.1f} ms | mean batch {row['mean_batch']:.2f}",
                      flush=True)
            if max_batch == 16:
                fraction = server_fraction(args, server)
            if max_batch == 1:
                overhead = transport_overhead(server, args, args.overhead_repeats)
        finally:
            server.stop()
    print(f"\n{'clients':>7} | {'batched req/s':>13} | {'serial req/s':>12} | {'ratio':>5} | "
          f"{'p99 batched':>11} | {'p99 serial':>10} | {'mean batch':>10}")
    for b, s in zip(results["16"], results["1"]):
        print(f"{b['clients']:>7} | {b['throughput_rps']:13.2f} | {s['throughput_rps']:12.2f} | "
              f"{b['throughput_rps'] / s['throughput_rps']:5.2f} | {b['p99_ms']:9.1f}ms | {s['p99_ms']:8.1f}ms | "
              f"{b['mean_batch']:10.2f}")
    print(f"\ntransport overhead at batch 1 (median): in-process model call {overhead['in_process_ms']:.1f} ms, "
          f"websocket round trip {overhead['ws_rtt_ms']:.1f} ms (+{overhead['ws_overhead_ms']:.1f} ms), "
          f"gRPC round trip {overhead['grpc_rtt_ms']:.1f} ms (+{overhead['grpc_overhead_ms']:.1f} ms)\n"
          "per call, round trip minus the server's own time (codec + wire): "
          f"websocket {overhead['ws_wire_ms']:.2f} ms, "
          f"gRPC {overhead['grpc_wire_ms']:.2f} ms")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_serve.json").write_text(json.dumps({"device": args.device, "threads": args.threads,
                                                           "results": results, "overhead": overhead,
                                                           "in_process_fraction": fraction}, indent=2))
    _plot(results, args.out / "bench_serve.png", args)
    print(f"wrote {args.out / 'bench_serve.json'} and bench_serve.png")


def compare_replicas(args) -> None:
    counts = [int(c) for c in args.clients.split(",")] if args.clients != "1,4,8,16" else [8]
    print(f"Ray Serve replicas: device {args.device}, {args.threads} torch thread(s) per replica, clients {counts}")
    rows = {}
    for replicas in (1, 2):
        server = start_bench_server(16, args, replicas=replicas)
        try:
            rows[replicas] = [closed_loop(server.port, n, args.seconds) for n in counts]
        finally:
            server.stop()
        for row in rows[replicas]:
            print(f"  {replicas} replica(s) | {row['clients']:>2} clients | {row['throughput_rps']:6.2f} req/s | "
                  f"p50 {row['p50_ms']:7.1f} ms | p99 {row['p99_ms']:7.1f} ms | mean batch {row['mean_batch']:.2f}")
    for one, two in zip(rows[1], rows[2]):
        ratio = two["throughput_rps"] / one["throughput_rps"]
        print(f"{one['clients']} clients: 2 replicas / 1 replica = {ratio:.2f}x")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_serve_ray.json").write_text(json.dumps({"rows": rows, "device": args.device}, indent=2))


def _plot(results, path: Path, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    for key, label in (("16", "--max-batch 16"), ("1", "--max-batch 1 (serial)")):
        xs = [r["clients"] for r in results[key]]
        a.plot(xs, [r["throughput_rps"] for r in results[key]], "o-", label=label)
        b.plot(xs, [r["p99_ms"] for r in results[key]], "o-", label=label)
    a.set(xlabel="concurrent clients", ylabel="requests / s", title="throughput")
    b.set(xlabel="concurrent clients", ylabel="ms", title="p99 latency")
    a.legend()
    fig.suptitle(f"cofact-serve, tiny checkpoint, {args.device}, {args.threads} torch thread(s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
