"""LIBERO evaluation throughput against one cofact-serve: 1 worker vs 2 workers, in one run.

Prints env steps/s and episodes/hour for each, their ratio, and the share of wall time spent
rendering, in policy calls, and in the rest (physics, image processing, bookkeeping). Writes
JSON and a PNG to --out.

    python bench/bench_libero.py [--episodes 4] [--max-steps 40] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from cofact_lab.serve_load import start_bench_server  # noqa: E402
from cofact_sim.evaluation import run_jobs  # noqa: E402
from cofact_sim.libero_environment import LiberoEnvironment  # noqa: E402
from cofact_sim.simulator import EpisodeSpec  # noqa: E402


def measure(port: int, workers: int, episodes: int, max_steps: int, suite: str, on_ray: bool = False) -> dict:
    from cofact_client import connect
    from cofact_client.metadata import ServerMetadata
    from cofact_sim import evaluation_settings
    from cofact_sim.libero_environment import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    evaluation = evaluation_settings.from_args(p.parse_args(
        ["--suite", suite, "--port", str(port), "--max-steps", str(max_steps), "--workers", str(workers),
         *(["--ray"] if on_ray else [])]), LiberoEnvironment.Options)
    policy = connect("127.0.0.1", port, "ws")
    meta = ServerMetadata.from_wire(policy.metadata)
    policy.close()
    setup = LiberoEnvironment.prepare(evaluation, meta)
    jobs = sorted((EpisodeSpec("none", i % 2, i // 2) for i in range(episodes)), key=lambda j: j.task_id)
    records: list[dict] = []
    t0 = time.perf_counter()
    def on_record(r: dict) -> None:
        records.append(r)
        print(f"    episode {len(records)}/{episodes} ({r['status']}, {r.get('wall_s', 0):.1f} s)", flush=True)

    run_jobs(LiberoEnvironment, setup, jobs, evaluation, meta, on_record)
    wall = time.perf_counter() - t0
    errors = [r for r in records if r["status"] == "error"]
    if errors:
        raise RuntimeError(f"{len(errors)} episode(s) failed: {errors[0].get('error')}")
    steps = sum(r["steps"] + 10 for r in records)  # + the wait steps
    ep_wall = sum(r["wall_s"] for r in records)
    render = sum(r["render_s"] for r in records)
    policy = sum(r["policy_s"] for r in records)
    return {"workers": workers, "episodes": episodes, "wall_s": wall, "env_steps_per_s": steps / wall,
            "episodes_per_hour": episodes / wall * 3600, "render_share": render / ep_wall,
            "policy_share": policy / ep_wall, "rest_share": 1 - (render + policy) / ep_wall}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="goal")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--device", default="cpu")
    p.add_argument("--ckpt", default=None)
    p.add_argument("--threads", type=int, default=1, help="server torch threads")
    p.add_argument("--max-wait-ms", type=float, default=5.0)
    p.add_argument("--ray", action="store_true", help="run the episodes as Ray tasks (a local Ray instance)")
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    args = p.parse_args(argv)
    server = start_bench_server(16, args)
    rows = []
    try:
        for workers in (1, 2):
            print(f"  {workers} worker(s): {args.episodes} episodes of {args.max_steps} steps", flush=True)
            rows.append(measure(server.port, workers, args.episodes, args.max_steps, args.suite, args.ray))
    finally:
        server.stop()
    print(f"\n{'workers':>7} | {'env steps/s':>11} | {'episodes/h':>10} | {'render':>6} | {'policy':>6} | {'rest':>6}")
    for r in rows:
        print(f"{r['workers']:>7} | {r['env_steps_per_s']:11.2f} | {r['episodes_per_hour']:10.1f} | "
              f"{r['render_share']:6.1%} | {r['policy_share']:6.1%} | {r['rest_share']:6.1%}")
    print(f"2 workers / 1 worker: {rows[1]['env_steps_per_s'] / rows[0]['env_steps_per_s']:.2f}x env steps/s "
          f"(episode wall time includes env creation and reset; server on {args.device}, {args.threads} thread(s))")
    args.out.mkdir(parents=True, exist_ok=True)
    name = "bench_libero_ray" if args.ray else "bench_libero"
    (args.out / f"{name}.json").write_text(json.dumps({"rows": rows, "args": vars(args)}, indent=2, default=str))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for i, r in enumerate(rows):
        left = 0.0
        for key, colour in (("render_share", "tab:blue"), ("policy_share", "tab:orange"), ("rest_share", "tab:gray")):
            ax.barh(i, r[key], left=left, color=colour, label=key.split("_")[0] if i == 0 else None)
            left += r[key]
    ax.set_yticks(range(len(rows)), [f"{r['workers']} worker(s)\n{r['env_steps_per_s']:.1f} steps/s" for r in rows])
    ax.set_xlabel("share of episode wall time")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / f"{name}.png", dpi=120)
    print(f"wrote {args.out / name}.json and {name}.png ({'Ray tasks' if args.ray else 'worker processes'})")


if __name__ == "__main__":
    main()
