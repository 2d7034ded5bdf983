"""The GPU check's steps (bench/gpu_check.sh runs each under its own time budget; one failing does not stop the rest).

    python bench/gpu_check.py STEP --out DIR --ckpt DIR [--dry-run]

Steps, each writing DIR/STEP.json (rows of checkpoint, measure, variant, batch, mode, value, unit, note):
  driver      the NVIDIA driver against torch's CUDA build; exits 1 with one line when CUDA is unusable
  checkpoint  a random checkpoint laid out like lerobot/pi05_libero_finetuned (two cameras at 256 px resized to the
              model's 224, an always-empty third, a 200-token prompt budget, state 8, action 7), unless --ckpt exists
  engine      per variant (eager, --cuda-graphs) x mode (none, opg, opg+ccr) x B (1, 8, 16): latency, and its ratio to
              none; the CCR solve's share of an opg+ccr batch; memory each row bucket adds; the graphs' actions
              against eager; which SDPA kernels run
  solver      the CCR eigen-solve per --ccr-solver at the checkpoint's shapes (bench_ccr_solver.py)
  bf16-gap    bfloat16 against float32 actions per mode (bench_bf16_gap.py)
  serve       cofact-serve --cuda-graphs --max-batch 16 with its log kept (DIR/server.log): a mix of prompt lengths
              and batch sizes through the websocket, throughput, and compiles/captures after /readyz from /metrics
  report      DIR/gpu_check.json and DIR/gpu_check.md from the steps' files and DIR/failures.txt

--dry-run: the same steps on the CPU, on a checkpoint of the same layout at the tiny model's dimensions, at B = 1, 2,
without --cuda-graphs (CUDA only): what a test runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]  # the checkout (lab/cofact_lab/ is two below it)

from cofact_server.model.params import CofactParams  # noqa: E402

MODES = {"none": CofactParams("none", 0.0, 0.0), "opg": CofactParams("opg", 2.0, 0.0),
         "opg+ccr": CofactParams("opg", 2.0, 0.15)}
VARIANTS = {"eager": {}, "cuda-graphs": {"cuda_graphs": True}}
BATCHES, DRY_BATCHES = (1, 8, 16), (1, 2)
MAX_BATCH = 16
GRAPH_TOLERANCE = 1e-3  # replaying the graph runs the eager kernels: only reduction order may differ
TASKS = ["go", "pick up the bowl", "put both the alphabet soup and the tomato sauce in the basket",
         " ".join(["pick up the black bowl next to the cookie box and place it on the plate"] * 8)]  # past 200 tokens
STEPS = ("driver", "checkpoint", "engine", "solver", "bf16-gap", "serve", "report")


@dataclass
class Row:
    checkpoint: str
    measure: str
    variant: str
    batch: int
    mode: str
    value: float | None
    unit: str
    note: str = ""


def progress(message: str) -> None:
    print(f"[gpu_check {time.strftime('%H:%M:%S')}] {message}", flush=True)


def device_of(args) -> str:
    return "cpu" if args.dry_run else "cuda"


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def write_rows(args, step: str, rows: list[Row], **extra) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{step}.json").write_text(json.dumps({"rows": [asdict(r) for r in rows], **extra}, indent=2))


# ------------------------------------------------------------------ driver
def step_driver(args) -> int:
    from cofact_server.cuda_build import build_for_driver, cuda_unusable_reason, nvidia_driver

    driver = nvidia_driver()
    facts = {"driver": driver, "torch": torch.__version__, "torch_cuda": torch.version.cuda,
             "build_for_driver": asdict(build_for_driver(driver)) if driver else None}
    if torch.cuda.is_available():
        facts.update(gpu=torch.cuda.get_device_name(), capability=list(torch.cuda.get_device_capability()),
                     memory_gb=torch.cuda.get_device_properties(0).total_memory / 2**30)
    write_rows(args, "driver", [], facts=facts)
    progress(f"driver {driver or 'none'}, torch {torch.__version__} (CUDA {torch.version.cuda}), "
             f"GPU {facts.get('gpu', 'none')}")
    if args.dry_run:
        return 0
    reason = cuda_unusable_reason()
    if reason:
        print(reason, file=sys.stderr)
        return 1
    return 0


# ------------------------------------------------------------------ checkpoint
def libero_layout_config(dtype: str):
    """lerobot/pi05_libero_finetuned's inputs on a full-size pi0.5."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 256, 256))
    return PI05Config(
        device="cpu", dtype=dtype, image_resolution=(224, 224), tokenizer_max_length=200, empty_cameras=1,
        input_features={"observation.images.image": image, "observation.images.image2": image,
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(8,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))})


def step_checkpoint(args) -> int:
    if (args.ckpt / "model.safetensors").exists():
        progress(f"{args.ckpt} exists")
        return 0
    t = time.perf_counter()
    if args.dry_run:
        from cofact_server.model.checkpoints.make_tiny import LIBERO_FINETUNED_SHAPE, make_tiny_checkpoint

        make_tiny_checkpoint(args.ckpt, **LIBERO_FINETUNED_SHAPE)
    else:
        from cofact_server.model.checkpoints.make_random_pi05 import make_random_pi05

        make_random_pi05(args.ckpt, "bfloat16", config=libero_layout_config("bfloat16"))
    progress(f"made {args.ckpt} in {time.perf_counter() - t:.0f} s")
    return 0


# ------------------------------------------------------------------ engine
def observations(engine, n: int, seed: int = 0) -> list[dict]:
    """n requests with the checkpoint's fed cameras at their own size (uint8), random state, varied prompts."""
    rng = np.random.default_rng(seed)
    fed = [k for k in engine.image_keys if "empty_camera" not in k]
    out = []
    for _ in range(n):
        obs = {k: rng.integers(0, 256, (*engine.config.image_features[k].shape[1:], 3), dtype=np.uint8) for k in fed}
        obs["observation.state"] = rng.uniform(-1, 1, engine.state_dim).astype(np.float32)
        obs["task"] = TASKS[2]
        out.append(obs)
    return out


def seeded(p: CofactParams, n: int) -> list[CofactParams]:
    return [CofactParams(p.mode, p.gamma, p.beta, seed=i) for i in range(n)]


def median_ms(fn, device, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def sdpa_kernels(engine, obs, params) -> list[str]:
    """The attention kernels (CUDA) or aten attention ops (CPU) one batch runs, from torch's profiler."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if engine.device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        engine.predict(obs, params)
        sync(engine.device)
    words = ("flash", "efficient", "fmha", "cudnn", "attention", "sdpa", "softmax")
    names = {e.key for e in prof.key_averages() if any(w in e.key.lower() for w in words)}
    return sorted(names)[:20]


def step_engine(args) -> int:
    from cofact_server.model.checkpoints.loading import load_policy
    from cofact_server.model.engine.cofact_pi05 import CofactPI05
    from cofact_server.model.engine.options import EngineOptions

    device, dtype = device_of(args), "bfloat16"
    batches = DRY_BATCHES if args.dry_run else BATCHES
    variants = ["eager"] if args.dry_run else list(VARIANTS)
    loaded = load_policy(str(args.ckpt), device=device, dtype=dtype)
    name, rows = "libero-layout random", []
    actions: dict[tuple[str, int], np.ndarray] = {}
    for variant in variants:
        engine = CofactPI05(loaded, EngineOptions(**VARIANTS[variant]).for_max_batch(MAX_BATCH))
        for b in batches:
            obs = observations(engine, b)
            before = (torch.cuda.memory_allocated(), torch.cuda.memory_reserved()) if device == "cuda" else None
            t = time.perf_counter()
            for p in MODES.values():  # the first batch of a bucket allocates its buffers (and captures its graph)
                engine.predict(obs, seeded(p, b))
            sync(device)
            first = time.perf_counter() - t
            if before is not None:  # allocated: live tensors; reserved: the allocator's and graph pools' blocks
                added = (torch.cuda.memory_allocated() - before[0]) / 2**20
                reserved = (torch.cuda.memory_reserved() - before[1]) / 2**20
                rows.append(Row(name, "memory", variant, b, "all", added, "MiB",
                                f"allocated by the bucket's buffers{' and graph' if variant == 'cuda-graphs' else ''}"
                                f"; reserved +{reserved:.0f} MiB; first batches {first:.1f} s"))
            none_ms = None
            for mode, p in MODES.items():
                params = seeded(p, b)
                ms = median_ms(lambda e=engine, o=obs, q=params: e.predict(o, q), device, args.repeats)
                none_ms = ms if mode == "none" else none_ms
                rows.append(Row(name, "latency", variant, b, mode, ms, "ms", f"{ms / none_ms:.2f} x none"))
                progress(f"{variant} {mode} B={b}: {ms:.1f} ms ({ms / none_ms:.2f} x none)")
            actions[variant, b] = engine.predict(obs, seeded(MODES["opg+ccr"], b))
            if variant == "eager":
                prepared = engine.prepare(obs, seeded(MODES["opg+ccr"], b))
                engine.profile, shares = True, []
                for _ in range(args.repeats):
                    engine.sample_actions(prepared)
                    total = sum(engine.timings.seconds.get(k, 0.0) for k in ("prefix", "denoise"))
                    shares.append(engine.timings.seconds.get("ccr", 0.0) / total)
                engine.profile = False
                rows.append(Row(name, "ccr_share", f"solver {engine.ccr.solver}", b, "opg+ccr",
                                statistics.median(shares), "share", "of prefix + denoise, profiled"))
        if variant != "eager":
            for b in batches:
                eager = actions["eager", b]
                gap = float(np.abs(actions[variant, b] - eager).max() / max(np.abs(eager).max(), 1e-12))
                rows.append(Row(name, "gap", variant, b, "opg+ccr", gap, "max|diff|/max|a|",
                                f"{'ok' if gap <= GRAPH_TOLERANCE else 'ABOVE'} tolerance {GRAPH_TOLERANCE:g}"))
        after = dict(engine.euler.after_ready)
        progress(f"{variant}: shapes met {engine.euler.shapes}, after ready {after}")
        del engine
    probe = CofactPI05(loaded)
    kernels = sdpa_kernels(probe, observations(probe, 1), seeded(MODES["opg+ccr"], 1))
    progress(f"attention kernels: {', '.join(kernels)}")
    write_rows(args, "engine", rows, sdpa_kernels=kernels)
    return 0


# ------------------------------------------------------------------ solver, bf16 gap
def step_solver(args) -> int:
    from cofact_lab.ccr_solver_timing import time_solvers
    from cofact_server.model.method import ccr

    batches = DRY_BATCHES if args.dry_run else BATCHES
    rows = []
    for r in time_solvers(list(batches), torch.device(device_of(args)), args.repeats):
        for solver in ccr.SOLVERS:
            rows.append(Row("kv-like deltas 256 x 256", "solve", solver, r["batch"], "opg+ccr", r[solver] * 1e3,
                            "ms", f"{r['matrices']} matrices; projector {r['projector_distance'][solver]:.1e} "
                                  "from eigh's"))
            progress(f"solve {solver} B={r['batch']}: {r[solver] * 1e3:.1f} ms")
    write_rows(args, "solver", rows)
    return 0


def step_bf16_gap(args) -> int:
    from cofact_lab.bf16_gap import bf16_gaps

    gaps = bf16_gaps(str(args.ckpt), device_of(args), 1 if args.dry_run else 4)
    rows = [Row("libero-layout random", "bf16_gap", table, 0, mode, g, "max|diff|/max|a|",
                "bfloat16 against float32 actions")
            for mode, by_table in gaps.items() for table, g in by_table.items()]
    for r in rows:
        progress(f"bf16 gap {r.mode} ({r.variant}): {r.value:.2e}")
    write_rows(args, "bf16-gap", rows)
    return 0


# ------------------------------------------------------------------ serve
def serve_command(args) -> list[str]:
    cmd = ["--ckpt", str(args.ckpt), "--device", device_of(args), "--max-batch", str(MAX_BATCH),
           "--max-queue", "1024", "--metrics-public"]
    if not args.dry_run:
        cmd += ["--dtype", "bfloat16", "--cuda-graphs"]
    return cmd


def scrape(port: int, name: str) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    out = {}
    for line in text.splitlines():
        if line.startswith(name + "{"):
            labels, value = line.rsplit(" ", 1)
            out[labels[len(name):]] = float(value)
    return out


def mixed_requests(metadata: dict, image_shape: tuple[int, int]):
    """Client i's request: random images and state of its own, one of TASKS' prompt lengths and one of MODES."""
    def request(i: int) -> tuple[dict, dict]:
        rng = np.random.default_rng(i)
        obs = {k: rng.integers(0, 256, (*image_shape, 3), dtype=np.uint8) for k in metadata["image_keys"]}
        obs[metadata["state_key"]] = rng.uniform(-1, 1, metadata["state_dim"]).astype(np.float32)
        obs[metadata["prompt_key"]] = TASKS[i % len(TASKS)]
        mode = list(MODES.values())[i % len(MODES)]
        return obs, {"mode": mode.mode, "gamma": mode.gamma, "beta": mode.beta, "seed": i}
    return request


def step_serve(args) -> int:
    from cofact_lab.serve_load import closed_loop
    from cofact_server.serving.launch import start_server

    log_path = args.out / "server.log"
    args.out.mkdir(parents=True, exist_ok=True)
    config = json.loads((args.ckpt / "config.json").read_text())
    fed = [v["shape"] for k, v in config["input_features"].items() if v["type"] == "VISUAL" and "empty" not in k]
    image_shape = tuple(fed[0][1:])
    t = time.perf_counter()
    with log_path.open("w") as log:  # the server's own words, kept whatever happens
        server = start_server(*serve_command(args), grpc=False, stdout=log, stderr=subprocess.STDOUT)
        try:
            try:
                server.wait_ready(args.ready_timeout)
            except Exception as exc:  # noqa: BLE001  (said with the server's own last line)
                tail = log_path.read_text().strip().splitlines()[-1:] or ["(no output)"]
                raise RuntimeError(f"the server did not become ready ({exc}); its last line: {tail[0]}") from None
            ready_s = time.perf_counter() - t
            progress(f"server ready in {ready_s:.0f} s (log: {log_path})")
            metadata = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/v1/metadata",
                                                         timeout=10).read())
            rows = [Row("libero-layout random", "ready", "server", 0, "", ready_s, "s", "start to /readyz")]
            for clients in (DRY_BATCHES if args.dry_run else (1, 8, 16)):
                r = closed_loop(server.port, clients, args.serve_seconds, mixed_requests(metadata, image_shape),
                                warmup_s=0.0, recv_timeout_s=120)
                rows.append(Row("libero-layout random", "throughput", "server", clients, "mixed", r["throughput_rps"],
                                "requests/s", f"p50 {r['p50_ms']:.1f} ms, p99 {r['p99_ms']:.1f} ms, mean batch "
                                              f"{r['mean_batch']:.1f}, {len(TASKS)} prompt lengths, 3 modes"))
                progress(f"{clients} clients: {r['throughput_rps']:.1f} requests/s, mean batch {r['mean_batch']:.1f}")
            after = scrape(server.port, "cofact_after_ready_total")
            for labels, value in after.items():
                rows.append(Row("libero-layout random", "after_ready", "server", 0, labels, value, "count",
                                "first met after /readyz (0: the warm-up covered every shape)"))
            progress(f"after ready: {after}")
        finally:
            server.stop()
    write_rows(args, "serve", rows, command=serve_command(args))
    return 0


# ------------------------------------------------------------------ report
def step_report(args) -> int:
    rows, extra = [], {}
    for step in STEPS[:-1]:
        path = args.out / f"{step}.json"
        if path.exists():
            doc = json.loads(path.read_text())
            rows += doc.pop("rows")
            extra[step] = doc
    failures = (args.out / "failures.txt").read_text().splitlines() if (args.out / "failures.txt").exists() else []
    facts = extra.get("driver", {}).get("facts", {})
    (args.out / "gpu_check.json").write_text(json.dumps({"dry_run": args.dry_run, **extra, "failures": failures,
                                                         "rows": rows}, indent=2))
    formats = {"share": "{:.1%}", "max|diff|/max|a|": "{:.2e}", "count": "{:.0f}"}
    lines = [f"GPU check: {facts.get('gpu', 'no GPU')}, driver {facts.get('driver')}, torch {facts.get('torch')} "
             f"(CUDA {facts.get('torch_cuda')}){', dry run on the CPU' if args.dry_run else ''}", "",
             "| checkpoint | measure | variant | B | mode | value | unit | note |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        value = "not run" if r["value"] is None else formats.get(r["unit"], "{:.1f}").format(r["value"])
        lines.append(f"| {r['checkpoint']} | {r['measure']} | {r['variant']} | {r['batch']} | {r['mode']} | {value} "
                     f"| {r['unit']} | {r['note']} |")
    if "engine" in extra:
        lines += ["", "Attention kernels: " + ", ".join(extra["engine"].get("sdpa_kernels", []))]
    lines += ["", "Failures: " + ("none" if not failures else "")] + [f"- {f}" for f in failures]
    (args.out / "gpu_check.md").write_text("\n".join(lines) + "\n")
    progress(f"report: {args.out / 'gpu_check.md'} ({len(rows)} rows, {len(failures)} failure(s))")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("step", choices=STEPS)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "gpu_check")
    parser.add_argument("--ckpt", type=Path, default=ROOT / "out" / "pi05_libero_layout_random")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--serve-seconds", type=float, default=8.0)
    parser.add_argument("--ready-timeout", type=float, default=300.0)
    parser.add_argument("--dry-run", action="store_true", help="on the CPU, at the tiny model's dimensions")
    args = parser.parse_args(argv)
    if args.dry_run:
        args.repeats, args.serve_seconds = 1, min(args.serve_seconds, 3.0)
        torch.set_num_threads(1)
    step = {"driver": step_driver, "checkpoint": step_checkpoint, "engine": step_engine, "solver": step_solver,
            "bf16-gap": step_bf16_gap, "serve": step_serve, "report": step_report}[args.step]
    try:
        return step(args)
    except Exception as exc:  # noqa: BLE001  (the script records the one line and goes on to the next step)
        print(f"{type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
