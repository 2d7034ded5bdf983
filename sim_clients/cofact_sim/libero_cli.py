"""`cofact-client libero`: evaluate a served policy on LIBERO (robosuite, headless)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="goal", choices=["spatial", "object", "goal", "10", "90"])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=None, help="server port (default 8000 for ws, 50051 for grpc)")
    p.add_argument("--transport", default="ws", choices=["ws", "grpc"])
    p.add_argument("--api-key", default=None)
    p.add_argument("--tasks", default="all", help='task ids, e.g. "0,3,5" or "0-4", or "all"')
    p.add_argument("--episodes", type=int, default=50, help="episodes per task (the benchmark has 50 initial states)")
    p.add_argument("--workers", type=int, default=1, help="parallel environment processes, each its own connection")
    p.add_argument("--mode", default=None, help="CofactVLA mode (default: the server's)")
    p.add_argument("--gamma", type=float, default=None)
    p.add_argument("--beta", type=float, default=None)
    p.add_argument("--replan-steps", type=int, default=5)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--max-steps", type=int, default=None, help="per-episode step limit (default: the suite's)")
    p.add_argument("--perturb", action="append", default=[], metavar="CATEGORY[:SEVERITY]",
                   help="camera, robot, language, light, background, noise, layout, or all (repeatable)")
    p.add_argument("--video-dir", default=None, help="write an MP4 per episode here")
    p.add_argument("--out", default="out/libero", help="episode log, summary.json and plot go here")
    p.add_argument("--wait-s", type=float, default=60.0, help="how long to wait for the server at start")
    p.add_argument("--ray", action="store_true", help="run episodes as Ray tasks (--workers: most in flight; "
                   "default: the cluster's CPUs)")
    p.add_argument("--ray-address", default=None, help='Ray cluster to join ("auto" for a running one); '
                   "default: start a local instance")


def parse_tasks(text: str, n_tasks: int) -> list[int]:
    if text == "all":
        return list(range(n_tasks))
    ids: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        ids += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    bad = [i for i in ids if not 0 <= i < n_tasks]
    if bad:
        raise SystemExit(f"cofact-client libero: task ids {bad} do not exist (the suite has {n_tasks} tasks)")
    return ids


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from cofact_client.cli_args import cofact_overrides, connect_or_report
    from cofact_sim import libero_env as le
    from cofact_sim.episode_log import EpisodeLog, episode_key, summary_table, write_summary
    from cofact_sim.libero_runner import EpisodeJob, RunConfig, run_jobs, run_jobs_on_ray
    from cofact_sim.perturbations import PerturbationSpec

    try:
        specs = [s for text in args.perturb for s in PerturbationSpec.parse(text)]
    except ValueError as exc:
        raise SystemExit(f"cofact-client libero: {exc}") from exc
    cofact = cofact_overrides(args)
    cfg = RunConfig(suite=args.suite, host=args.host, port=args.port, transport=args.transport,
                    api_key=args.api_key, replan_steps=args.replan_steps, seed=args.seed, max_steps=args.max_steps,
                    cofact=cofact, video_dir=args.video_dir, connect_timeout_s=args.wait_s)
    probe = connect_or_report(args, "cofact-client libero")  # fail early and clearly when nothing listens
    if probe is None:
        return 2
    server_meta = probe.metadata
    probe.close()

    tasks = le.load_suite(args.suite)
    task_ids = parse_tasks(args.tasks, len(tasks))
    conditions = specs or [None]
    log = EpisodeLog(Path(args.out))
    done = log.done()
    jobs = [EpisodeJob(t, e, spec) for spec in conditions for t in task_ids for e in range(args.episodes)]
    todo = [j for j in jobs if (j.condition, j.task_id, j.episode) not in done]
    (Path(args.out) / "run.json").write_text(json.dumps({"argv": sys.argv[1:], "server": server_meta,
                                                         "config": {**vars(args)}}, indent=2, default=str))
    where = "Ray" if args.ray else f"{args.workers} worker(s)"
    print(f"LIBERO-{args.suite}: {len(jobs)} episodes ({len(task_ids)} tasks x {args.episodes} x "
          f"{len(conditions)} condition(s)), {len(jobs) - len(todo)} already in {log.path}, {len(todo)} to run "
          f"on {where}", flush=True)
    successes = sum(1 for r in log.records() if r["status"] == "success")
    finished = len(jobs) - len(todo)
    bar = tqdm(total=len(jobs), initial=finished, unit="ep", dynamic_ncols=True)

    def on_record(record: dict) -> None:
        nonlocal successes, finished
        record.setdefault("task", tasks[record["task_id"]].instruction)
        record.setdefault("suite", args.suite)
        record.setdefault("steps", 0)
        log.append(record)
        finished += 1
        successes += record["status"] == "success"
        bar.update(1)
        bar.set_postfix(success=f"{successes / finished:.0%}", last=record["status"])

    t0 = time.perf_counter()
    try:
        if args.ray:
            run_jobs_on_ray(cfg, todo, args.workers if args.workers > 1 else None, on_record, args.ray_address)
        else:
            run_jobs(cfg, todo, args.workers, on_record)
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {finished} of {len(jobs)} episodes are in {log.path}; rerun the same command to "
              f"resume", file=sys.stderr)
        return 130
    finally:
        bar.close()
    wanted = {(j.condition, j.task_id, j.episode) for j in jobs}
    records = [r for r in log.records() if episode_key(r) in wanted]
    summary = write_summary(Path(args.out), records, f"LIBERO-{args.suite}")
    print(summary_table(summary))
    print(f"wrote {log.path}, {Path(args.out) / 'summary.json'} and {Path(args.out) / 'success_per_task.png'} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0
