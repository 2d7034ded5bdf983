"""`make demo`: start cofact-serve on the bundled tiny checkpoint and run one short LIBERO-goal episode
through `cofact-client libero`; then cofact-serve on the bundled reach checkpoint (trained on the
confounded reaching world) and a short `conflict` evaluation through `cofact-client reach`, `none`
against `opg+ccr`, printing the two success rates."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from cofact_server.model.checkpoint import BUNDLED
from cofact_server.serving.launch import start_server

ARMS = {"none": ["--mode", "none", "--gamma", "0", "--beta", "0"],
        "opg+ccr": ["--mode", "opg", "--gamma", "2", "--beta", "0.15"]}


def libero_episode(args) -> int:
    server = start_server("--threads", "1", "--device", "cpu", grpc=False)
    try:
        server.wait_ready(120)
        print(f"cofact-serve (tiny checkpoint) is up on port {server.port}; running one LIBERO-goal episode",
              flush=True)
        return subprocess.run([sys.executable, "-m", "cofact_client.cli", "libero", "--suite", "goal", "--tasks",
                               "0", "--episodes", "1", "--max-steps", str(args.max_steps), "--port",
                               str(server.port), "--out", f"{args.out}/libero",
                               "--video-dir", f"{args.out}/libero/videos"]).returncode
    finally:
        server.stop()


def reach_conflict(args) -> int:
    server = start_server("--ckpt", "reach", "--threads", "2", "--device", "cpu", "--max-batch", "16", grpc=False)
    rates = {}
    try:
        server.wait_ready(120)
        print(f"cofact-serve (reach checkpoint) is up on port {server.port}; {args.reach_episodes} conflict "
              f"episodes per arm (the instruction names a non-dominant object)", flush=True)
        for arm, flags in ARMS.items():
            out = Path(args.out) / "reach" / arm.replace("+", "_")
            rc = subprocess.run([sys.executable, "-m", "cofact_client.cli", "reach", "--split", "conflict",
                                 "--episodes", str(args.reach_episodes), "--workers", "8", "--port", str(server.port),
                                 "--out", str(out), *flags], stdout=subprocess.DEVNULL).returncode
            if rc != 0:
                return rc
            records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
            rates[arm] = sum(r["success"] for r in records) / len(records)
    finally:
        server.stop()
    print("reach world, conflict split: " + ", ".join(f"{arm} {100 * r:.0f}%" for arm, r in rates.items()) +
          f" ({args.reach_episodes} episodes each; the benchmark's 200-episode figures are in the README)")
    return 0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--reach-episodes", type=int, default=40)
    p.add_argument("--out", default="out/demo", help="emptied first: every demo starts afresh")
    args = p.parse_args(argv)
    shutil.rmtree(args.out, ignore_errors=True)  # the clients resume a folder; a demo should not
    rc = libero_episode(args)
    if rc == 0 and BUNDLED["reach"].is_dir():
        rc = reach_conflict(args)
    sys.exit(rc)


if __name__ == "__main__":
    main()
