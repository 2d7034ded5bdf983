"""A full-size pi0.5 (3.35 B parameters, seeded random weights) served by cofact-serve on this CPU.

1. bfloat16 against float32 matmuls on this CPU (which dtype the model can run in);
2. `cofact-make-random-pi05 --out DIR` unless DIR exists;
3. cofact-serve --ckpt DIR (websocket only, one thread, batch 1) until /readyz: load and warm-up time,
   peak RSS of the server process (VmHWM);
4. one request per mode (none, opg, opg+ccr) through the unmodified openpi client: latency and the
   full/none ratio;
5. after the server has exited (never two full-size models at once), one prefix pass in this process:
   per CCR layer and K/V, the eigenvalues of Delta = Sigma_cf - Sigma_f at d = 256, and how many
   directions each threshold rule keeps (relative: lambda > eps * max|lambda|; absolute: lambda > eps),
   before and after the top_k cap.

    nice -n 15 .venv/bin/python bench/bench_fullsize.py --ckpt out/pi05_random [--dtype float32]

Random weights: the figures measure the system (memory, load, latency, the CCR solve at full width), not a
policy; the eigenvalue counts describe a random network's K/V statistics, not a trained one's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
MODES = {"none": {"mode": "none", "gamma": 0.0, "beta": 0.0},
         "opg": {"mode": "opg", "gamma": 2.0, "beta": 0.0},
         "opg+ccr": {"mode": "opg", "gamma": 2.0, "beta": 0.15}}
TASK = "open the top drawer and put the bowl inside"


def matmul_probe(sizes=(512, 1024), repeats: int = 2) -> list[dict]:
    rows = []
    for n in sizes:
        a, b = torch.randn(n, n), torch.randn(n, n)
        row = {"n": n}
        for dtype in (torch.float32, torch.bfloat16):
            x, y = a.to(dtype), b.to(dtype)
            best = min(_timed(lambda x=x, y=y: x @ y) for _ in range(repeats))
            row[str(dtype).removeprefix("torch.")] = best
        row["ratio"] = row["bfloat16"] / row["float32"]
        rows.append(row)
        flops = 2 * n ** 3
        print(f"  matmul {n}x{n}: float32 {row['float32'] * 1e3:.1f} ms ({flops / row['float32'] / 1e9:.1f} GFLOP/s), "
              f"bfloat16 {row['bfloat16'] * 1e3:.1f} ms ({flops / row['bfloat16'] / 1e9:.2f} GFLOP/s): "
              f"bfloat16 {row['ratio']:.0f}x slower", flush=True)
    return rows


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def libero_observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-1, 1, 8).astype(np.float32), "prompt": TASK}


class RssWatch(threading.Thread):
    """Polls a process's RSS (and reads its kernel high-water mark) while it runs."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.peak, self.hwm, self.anon, self.stop = pid, 0, 0, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.5):
            status = _status(self.pid)
            self.peak = max(self.peak, status.get("VmRSS", 0))
            self.hwm = max(self.hwm, status.get("VmHWM", 0))
            # RSS counts the pages of the mapped weights file as they are read (reclaimable); RssAnon is the heap
            self.anon = max(self.anon, status.get("RssAnon", 0))


def _status(pid: int) -> dict[str, int]:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    return {k: int(v.split()[0]) * 1024 for k, v in re.findall(r"^((?:Vm|Rss)\w+):\s+(.*)$", text, re.M)}


def log_times(log_text: str) -> dict[str, float]:
    """Seconds since the epoch of the server's "loading checkpoint", "warming up" and "ready" lines."""
    from datetime import datetime

    out = {}
    for key, pattern in (("loading", "loading checkpoint"), ("warming", "warming up"), ("ready", "cofact-serve ready")):
        m = re.search(rf"^(\d{{4}}-\d\d-\d\d \d\d:\d\d:\d\d,\d+) .*{pattern}", log_text, re.M)
        if m:
            out[key] = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
    return out


def serve_and_measure(args) -> dict:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from cofact_server.serving.launch import start_server

    log_path = Path(args.out) / "serve.log"
    t_start = time.time()
    # long timeouts: on a busy CPU one full-size request can take minutes, during which the session is silent
    server = start_server("--ckpt", str(args.ckpt), "--device", "cpu", "--dtype", args.dtype,
                          "--threads", str(args.threads), "--max-batch", "1", "--key-map", args.key_map,
                          "--request-timeout-s", "7200", "--idle-timeout-s", "7200", "--handshake-timeout-s", "600",
                          grpc=False, stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
    watch = RssWatch(server.proc.pid)
    watch.start()
    result: dict = {}
    try:
        while not server.ready():
            if server.proc.poll() is not None:
                raise RuntimeError(f"cofact-serve exited ({server.proc.returncode}):\n{log_path.read_text()[-3000:]}")
            time.sleep(2)
            if int(time.time() - t_start) % 30 < 2:
                print(f"  waiting for /readyz: {time.time() - t_start:.0f} s, server RSS {watch.peak / 2**30:.1f} GiB",
                      flush=True)
        ready_s = time.time() - t_start
        times = log_times(log_path.read_text())
        result["ready_s"] = ready_s
        if {"loading", "warming", "ready"} <= times.keys():
            result["startup_s"] = times["loading"] - t_start  # imports, checks, model build on the meta device
            result["load_s"] = times["warming"] - times["loading"]
            result["warmup_s"] = times["ready"] - times["warming"]
        result["rss_after_load"] = _status(server.proc.pid).get("VmRSS", 0)
        print(f"  ready after {ready_s:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in result.items()
                                                          if k.endswith("_s") and k != "ready_s") + ")", flush=True)
        client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        result["latency_s"], result["server_infer_ms"] = {}, {}
        for name, params in MODES.items():
            obs = {**libero_observation(), "cofact": params}
            t = time.perf_counter()
            reply = client.infer(obs)
            result["latency_s"][name] = time.perf_counter() - t
            result["server_infer_ms"][name] = reply.get("server_timing", {}).get("infer_ms")
            actions = np.asarray(reply["actions"])
            print(f"  {name:8s} {result['latency_s'][name]:.1f} s, actions {list(actions.shape)}, finite "
                  f"{bool(np.isfinite(actions).all())}", flush=True)
        status = _status(server.proc.pid)
        result["peak_rss"] = max(status.get("VmHWM", 0), watch.hwm, watch.peak)
        result["peak_rss_anon"] = max(watch.anon, status.get("RssAnon", 0))
    finally:
        watch.stop.set()
        server.stop()
    return result


def ccr_direction_counts(args) -> dict:
    """One factual + counterfactual prefix pass in process; eigenvalues of Delta per CCR layer and K/V."""
    from cofact_server.model import ccr
    from cofact_server.model.checkpoint import load_policy
    from cofact_server.model.cofact_pi05 import CofactPI05
    from cofact_server.model.counterfactual import prefix_with_counterfactual
    from cofact_server.model.key_maps import PRESETS

    engine = CofactPI05(load_policy(args.ckpt, device="cpu", dtype=args.dtype))
    wire = libero_observation()
    obs = {f: wire[w] for w, f in PRESETS[args.key_map].items() if f is not None and w in wire}
    obs["task"] = wire["prompt"]
    batch = engine.prepare([obs])
    with torch.no_grad():
        pad_masks, cache = prefix_with_counterfactual(engine.model, batch.images, batch.image_masks, batch.tokens,
                                                      batch.token_masks, batch.task_masks, [0])
    eps, top_k = engine.ccr.eps, engine.ccr.top_k
    rows = []
    for layer in engine.ccr.layers:
        for kind, t in (("K", cache.layers[layer].keys), ("V", cache.layers[layer].values)):
            sigma_f = ccr.masked_covariance(t[0, 0], pad_masks[0])
            sigma_cf = ccr.masked_covariance(t[1, 0], pad_masks[1])
            lam = torch.linalg.eigvalsh(sigma_cf - sigma_f)
            relative = int((lam > eps * lam.abs().max()).sum())
            absolute = int((lam > eps).sum())
            rows.append({"layer": layer, "kv": kind, "d": lam.numel(), "positive": int((lam > 0).sum()),
                         "max_abs_lambda": float(lam.abs().max()), "relative": relative,
                         "relative_capped": min(relative, top_k), "absolute": absolute,
                         "absolute_capped": min(absolute, top_k)})
    return {"eps": eps, "top_k": top_k, "task_tokens": int(batch.task_masks.sum()), "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, default=ROOT / "out" / "pi05_random")
    p.add_argument("--make-dtype", default="bfloat16", choices=["float32", "bfloat16"],
                   help="storage dtype when the checkpoint has to be written")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="the dtype served in")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--key-map", default="pi05_base")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "fullsize")
    p.add_argument("--skip-ccr-counts", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict = {"threads": args.threads, "dtype": args.dtype}
    print(f"1. matmuls on this CPU, {args.threads} thread(s)", flush=True)
    report["matmul"] = matmul_probe()
    if not (args.ckpt / "model.safetensors").is_file():
        print(f"2. writing {args.ckpt} (cofact-make-random-pi05 --dtype {args.make_dtype})", flush=True)
        t = time.time()
        subprocess.run([sys.executable, "-m", "cofact_server.model.random_pi05", "--out", str(args.ckpt), "--dtype",
                        args.make_dtype], check=True)
        report["make_s"] = time.time() - t
    size = sum(f.stat().st_size for f in args.ckpt.rglob("*") if f.is_file())
    report["checkpoint_bytes"] = size
    print(f"2. checkpoint {args.ckpt}: {size / 1e9:.2f} GB on disk", flush=True)
    print(f"3-4. cofact-serve --ckpt {args.ckpt} --dtype {args.dtype} --threads {args.threads}", flush=True)
    report["serve"] = s = serve_and_measure(args)
    lat = s["latency_s"]
    print(f"   peak RSS {s['peak_rss'] / 2**30:.1f} GiB (anonymous memory {s['peak_rss_anon'] / 2**30:.1f} GiB, "
          f"the rest pages of the mapped weights file); latency none {lat['none']:.1f} s, opg {lat['opg']:.1f} s, "
          f"opg+ccr {lat['opg+ccr']:.1f} s; full/none {lat['opg+ccr'] / lat['none']:.2f}x, opg/none "
          f"{lat['opg'] / lat['none']:.2f}x (one request each: no interval)", flush=True)
    if not args.skip_ccr_counts:
        print("5. CCR directions kept per layer and K/V (in process, after the server exited)", flush=True)
        report["ccr"] = c = ccr_direction_counts(args)
        print(f"   eps {c['eps']:g}, top_k {c['top_k']}, {c['task_tokens']} task tokens masked")
        print("   layer K/V    d  lambda>0  max|lambda|  relative (capped)  absolute (capped)")
        for r in c["rows"]:
            print(f"   {r['layer']:5d} {r['kv']:3s} {r['d']:4d} {r['positive']:9d} {r['max_abs_lambda']:12.4g} "
                  f"{r['relative']:9d} ({r['relative_capped']:2d}) {r['absolute']:10d} ({r['absolute_capped']:2d})")
    (args.out / "fullsize.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out / 'fullsize.json'}")


if __name__ == "__main__":
    main()
