"""cofact-serve's start-up on a checkpoint: seconds from the process start to /readyz, split by the server's own
log lines (start -> `loading checkpoint`: imports, the pre-serve check, the meta-device build; -> `warming up`: the
weights; -> ready: the warm-up requests).

    python bench/bench_startup.py --ckpt out/pi05_random     # the full-size random pi0.5 (cofact-make-random-pi05)

Before and after a change: `--server-source DIR` runs the server from another source tree (a `git worktree` of the
earlier commit), the same checkpoint and flags.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

from cofact_lab.fullsize_bench import RssWatch, log_times
from cofact_server.serving.launch import start_server  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", type=Path, required=True)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--key-map", default="pi05_base")
    p.add_argument("--out", type=Path, default=Path("bench/results/startup.json"))
    p.add_argument("--server-source", type=Path, default=None,
                   help="a source tree whose server and client packages the server runs (default: this one)")
    args = p.parse_args()
    env = dict(os.environ)
    if args.server_source:  # its packages first on the server's path
        env["PYTHONPATH"] = os.pathsep.join(str(args.server_source / d) for d in ("server", "client", "sim_clients"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    log_path = args.out.with_suffix(".log")
    t_start = time.time()
    server = start_server("--ckpt", str(args.ckpt), "--device", "cpu", "--dtype", "float32", "--threads",
                          str(args.threads), "--max-batch", "1", "--key-map", args.key_map, grpc=False,
                          stdout=open(log_path, "w"), stderr=subprocess.STDOUT, env=env)
    watch = RssWatch(server.proc.pid)
    watch.start()
    try:
        while not server.ready():
            if server.proc.poll() is not None:
                raise SystemExit(f"cofact-serve exited ({server.proc.returncode}):\n{log_path.read_text()[-3000:]}")
            time.sleep(1)
            if int(time.time() - t_start) % 30 == 0:
                print(f"  waiting for /readyz: {time.time() - t_start:.0f} s, RSS {watch.peak / 2**30:.1f} GiB",
                      flush=True)
        result = {"ready_s": time.time() - t_start, "threads": args.threads,
                  "server_source": str(args.server_source or Path(__file__).resolve().parents[2]),
                  "load_at_ready": os.getloadavg()}
        times = log_times(log_path.read_text())
        if {"loading", "warming", "ready"} <= times.keys():
            result |= {"startup_s": times["loading"] - t_start, "load_s": times["warming"] - times["loading"],
                       "warmup_s": times["ready"] - times["warming"]}
    finally:
        watch.stop.set()
        server.stop()
    result["peak_rss_gib"] = watch.peak / 2**30
    print(json.dumps(result, indent=2))
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
