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
   before and after the top_k cap;
6. in the same process, on the same weights: the prefix tokens per request (real, computed in the compact
   layout, computed in lerobot's), and the prefix phase and predict of one request in lerobot's prefix
   layout ("before": empty cameras and prompt padding computed, masked) and the compact one ("after").

    nice -n 15 .venv/bin/python bench/bench_fullsize.py --ckpt out/pi05_random [--dtype float32] [--device cuda]
    nice -n 15 .venv/bin/python bench/bench_fullsize.py --skip-serve --skip-ccr-counts  # step 6 only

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

import numpy as np
import torch

from cofact_client.vocabulary import PRESETS

ROOT = Path(__file__).resolve().parents[2]  # the checkout (lab/cofact_lab/ is two below it)
MODES = {name: dict(PRESETS[name]) for name in ("none", "opg", "opg+ccr")}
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
    server = start_server("--ckpt", str(args.ckpt), "--device", args.device, "--dtype", args.dtype,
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


def load_engine(args):
    from cofact_server.model.checkpoints.loading import load_policy
    from cofact_server.model.engine.cofact_pi05 import CofactPI05

    return CofactPI05(load_policy(args.ckpt, device=args.device, dtype=args.dtype))


def engine_observation(args) -> dict:
    """The LIBERO observation under the checkpoint's feature keys (cameras the key map leaves out stay empty)."""
    from cofact_server.model.checkpoints.key_maps import PRESETS

    wire = libero_observation()
    obs = {f: wire[w] for w, f in PRESETS[args.key_map].items() if f is not None and w in wire}
    obs["task"] = wire["prompt"]
    return obs


def prefix_layouts(engine, args, repeats: int) -> dict:
    """Prefix tokens per request and, interleaved, the prefix phase and predict of one request in lerobot's prefix
    layout (before) and the compact one (after), per mode of --layout-modes (same weights, one process)."""
    import statistics

    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_server.model.params import CofactParams

    engines = {"before": CofactPI05(engine.loaded, ccr_settings=engine.ccr, compact_prefix=False), "after": engine}
    obs = engine_observation(args)
    out: dict = {"tokens": {}}
    vision = engine.model.paligemma_with_expert.paligemma.config.vision_config
    per_camera = (vision.image_size // vision.patch_size) ** 2  # SigLIP's tokens per image
    for name, eng in engines.items():  # counted from the prepared inputs: a full-size prefix pass takes minutes here
        batch = eng.prepare([obs])
        real = sum(int(m.sum()) for m in batch.image_masks) * per_camera + int(batch.token_masks.sum())
        out["tokens"][name] = {"real": real, "computed": len(batch.images) * per_camera + batch.tokens.shape[1]}
    t = out["tokens"]
    print(f"   prefix tokens per request: {t['after']['real']} real; computed {t['before']['computed']} in lerobot's "
          f"layout, {t['after']['computed']} in the compact one", flush=True)
    for mode in args.layout_modes.split(","):
        params = [CofactParams(**MODES[mode], seed=0)]
        samples: dict[str, list[tuple[float, float]]] = {name: [] for name in engines}
        for r in range(repeats):
            for name, eng in engines.items():
                eng.profile = True
                t0 = time.perf_counter()
                eng.predict([obs], params)
                total = time.perf_counter() - t0
                eng.profile = False
                samples[name].append((eng.timings.seconds["prefix"], total))
                print(f"   {mode:8s} {name:6s} round {r + 1}/{repeats}: prefix {samples[name][-1][0]:.1f} s, "
                      f"predict {total:.1f} s", flush=True)
        med = {name: [statistics.median(x[i] for x in rows) for i in (0, 1)] for name, rows in samples.items()}
        out[mode] = {name: {"prefix_s": m[0], "predict_s": m[1]} for name, m in med.items()}
        (pb, tb), (pa, ta) = med["before"], med["after"]
        print(f"   {mode:8s} prefix {pb:.1f} s -> {pa:.1f} s ({pb / pa:.2f}x), predict {tb:.1f} s -> {ta:.1f} s "
              f"({tb / ta:.2f}x)", flush=True)
    return out


def ccr_direction_counts(args, engine) -> dict:
    """One factual + counterfactual prefix pass in process; eigenvalues of Delta per CCR layer and K/V."""
    from cofact_server.model.engine.counterfactual import prefix_with_counterfactual
    from cofact_server.model.method import ccr

    batch = engine.prepare([engine_observation(args)])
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
    p.add_argument("--device", default="cpu", help="the device the server and the in-process steps run on")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--key-map", default="pi05_base")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "fullsize")
    p.add_argument("--skip-ccr-counts", action="store_true")
    p.add_argument("--skip-serve", action="store_true", help="leave out steps 3-4 (cofact-serve)")
    p.add_argument("--layout-repeats", type=int, default=1, help="step 6: rounds per layout and mode (median)")
    p.add_argument("--layout-modes", default="none,opg+ccr", help="step 6: the modes (of none, opg, opg+ccr)")
    args = p.parse_args()
    unknown = sorted(set(args.layout_modes.split(",")) - set(MODES))
    if unknown:
        p.error(f"--layout-modes: unknown {unknown}; expected some of {list(MODES)}")
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    report: dict = {"threads": args.threads, "dtype": args.dtype, "device": args.device,
                    "load_average": os.getloadavg()}
    if args.device == "cpu":
        print(f"1. matmuls on this CPU, {args.threads} thread(s)", flush=True)
        report["matmul"] = matmul_probe()
    if not (args.ckpt / "model.safetensors").is_file():
        print(f"2. writing {args.ckpt} (cofact-make-random-pi05 --dtype {args.make_dtype})", flush=True)
        t = time.time()
        subprocess.run([sys.executable, "-m", "cofact_server.model.checkpoints.make_random_pi05",
                        "--out", str(args.ckpt),
                        "--dtype", args.make_dtype], check=True)
        report["make_s"] = time.time() - t
    size = sum(f.stat().st_size for f in args.ckpt.rglob("*") if f.is_file())
    report["checkpoint_bytes"] = size
    print(f"2. checkpoint {args.ckpt}: {size / 1e9:.2f} GB on disk", flush=True)
    if not args.skip_serve:
        print(f"3-4. cofact-serve --ckpt {args.ckpt} --device {args.device} --dtype {args.dtype} --threads "
              f"{args.threads}", flush=True)
        report["serve"] = s = serve_and_measure(args)
        lat = s["latency_s"]
        print(f"   peak RSS {s['peak_rss'] / 2**30:.1f} GiB (anonymous memory {s['peak_rss_anon'] / 2**30:.1f} GiB, "
              f"the rest pages of the mapped weights file); latency none {lat['none']:.1f} s, opg {lat['opg']:.1f} s, "
              f"opg+ccr {lat['opg+ccr']:.1f} s; full/none {lat['opg+ccr'] / lat['none']:.2f}x, opg/none "
              f"{lat['opg'] / lat['none']:.2f}x (one request each: no interval)", flush=True)
    print(f"loading {args.ckpt} in process ({args.device}, {args.dtype})", flush=True)
    engine = load_engine(args)
    if not args.skip_ccr_counts:
        print("5. CCR directions kept per layer and K/V (in process, after the server exited)", flush=True)
        report["ccr"] = c = ccr_direction_counts(args, engine)
        print(f"   eps {c['eps']:g}, top_k {c['top_k']}, {c['task_tokens']} task tokens masked")
        print("   layer K/V    d  lambda>0  max|lambda|  relative (capped)  absolute (capped)")
        for r in c["rows"]:
            print(f"   {r['layer']:5d} {r['kv']:3s} {r['d']:4d} {r['positive']:9d} {r['max_abs_lambda']:12.4g} "
                  f"{r['relative']:9d} ({r['relative_capped']:2d}) {r['absolute']:10d} ({r['absolute_capped']:2d})")
    print(f"6. the prefix layouts at batch 1 (in process, {args.layout_repeats} round(s) each)", flush=True)
    report["prefix_layouts"] = prefix_layouts(engine, args, args.layout_repeats)
    (args.out / "fullsize.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out / 'fullsize.json'}")


if __name__ == "__main__":
    main()
