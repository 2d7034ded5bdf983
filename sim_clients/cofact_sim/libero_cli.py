"""`cofact-client libero`: evaluate a served policy on LIBERO (robosuite, headless)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cofact_client.cli_args import DefaultsHelpFormatter

    p.formatter_class = DefaultsHelpFormatter
    p.add_argument("--suite", default="goal", help="spatial, object, goal, 10 or 90; openpi's names (libero_goal, "
                   "...) and LIBERO-Pro's (libero_goal_swap, ...) too")
    p.add_argument("--pro", default=None, metavar="FAMILIES",
                   help="LIBERO-Pro variants of the suite, each its own condition: comma-separated families "
                   "(lan, object, swap, task, with_mug, with_milk, with_yellow_book, ...) or all")
    p.add_argument("--host", default="127.0.0.1", help="policy server host")
    p.add_argument("--port", type=int, default=None, help="server port (default 8000 for ws, 50051 for grpc)")
    p.add_argument("--transport", default="ws", choices=["ws", "grpc"], help="websocket (openpi protocol) or gRPC")
    p.add_argument("--api-key", default=None, help="the server's api key, if it has one (never written to disk)")
    p.add_argument("--tasks", default="all", help='task ids, e.g. "0,3,5" or "0-4", or "all"')
    p.add_argument("--episodes", type=int, default=50, help="episodes per task (the benchmark has 50 initial states)")
    p.add_argument("--workers", type=int, default=1, help="parallel environment processes, each its own connection")
    p.add_argument("--mode", default=None, help="CofactVLA mode (default: the server's)")
    p.add_argument("--gamma", type=float, default=None, help="guidance scale (default: the server's)")
    p.add_argument("--beta", type=float, default=None, help="CCR strength (default: the server's)")
    p.add_argument("--replan-steps", type=int, default=5, help="actions executed from each chunk (openpi: 5)")
    p.add_argument("--seed", type=int, default=7, help="environment, global NumPy and perturbation seed (openpi: 7)")
    p.add_argument("--max-steps", type=int, default=None, help="per-episode step limit (default: the suite's)")
    p.add_argument("--perturb", action="append", default=[], metavar="CATEGORY[:SEVERITY]",
                   help="camera, robot, language, light, background, noise, layout, or all (repeatable)")
    p.add_argument("--video-dir", default=None, help="write an MP4 per episode here")
    p.add_argument("--out", default="out/libero", help="episode log, summary.json and plot go here; a rerun "
                   "with the same settings resumes, one with other settings is refused")
    p.add_argument("--retry-errors", action="store_true", help="on resume, run again the episodes that ended "
                   "in an error (a failed policy call or environment)")
    p.add_argument("--wait-s", type=float, default=60.0, help="how long to wait for the server at start")
    p.add_argument("--ray", action="store_true", help="run episodes as Ray tasks (--workers: most in flight; "
                   "default: the cluster's CPUs)")
    p.add_argument("--ray-address", default=None, help='Ray cluster to join ("auto" for a running one); '
                   "default: start a local instance")


def parse_tasks(text: str, n_tasks: int) -> list[int]:
    """"all", "0,3,5" or "0-4" -> task ids; a ValueError that names the problem otherwise."""
    if text == "all":
        return list(range(n_tasks))
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            ids += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise ValueError(f"--tasks {text!r}: expected task ids such as 0,3,5 or 0-4, or all") from None
    bad = [i for i in ids if not 0 <= i < n_tasks]
    if bad:
        raise ValueError(f"--tasks: task ids {bad} do not exist (the suite has {n_tasks} tasks)")
    return ids


def pro_conditions(suite: str, text: str | None) -> list[str]:
    """--pro's families for this suite ("all": every family it can run here); a clear error otherwise."""
    from cofact_sim import libero_env as le

    if not text:
        return []
    available = le.pro_families(suite)
    if not available:
        raise ValueError(f"--pro: LIBERO-Pro has no variants of the {suite} suite (it has them for "
                         f"{', '.join(le.PRO_BASES)})")
    if text == "all":
        return available
    families = [f.strip() for f in text.split(",") if f.strip()]
    for family in families:
        if family not in available:
            problem = le.pro_problem(suite, family) if family in le.PRO_FAMILIES else f"unknown family {family!r}"
            raise ValueError(f"--pro {family}: {problem}; this suite runs {', '.join(available)} or all")
    return families


def plan_conditions(args: argparse.Namespace) -> tuple:
    """(base suite, LIBERO-Pro families, perturbation specs, tasks per family, task ids) from the command
    line; a ValueError that names the problem otherwise."""
    from cofact_sim import libero_env as le
    from cofact_sim.perturbations import PerturbationSpec

    suite, suite_family = le.resolve_suite(args.suite)
    families = pro_conditions(suite, args.pro)
    if suite_family and suite_family not in families:
        families.insert(0, suite_family)
    specs = [s for text in args.perturb for s in PerturbationSpec.parse(text)]
    tasks = {None: le.load_suite(suite)} | {f: le.load_suite(suite, f) for f in families}
    return suite, families, specs, tasks, parse_tasks(args.tasks, min(len(t) for t in tasks.values()))


def run(args: argparse.Namespace) -> int:
    prog = "cofact-client libero"
    from tqdm import tqdm

    from cofact_client.cli_args import applied_defaults, connect_or_report, params_or_report, recordable_run
    from cofact_sim.episode_log import EpisodeLog, SettingsMismatch, all_errors, summary_table, write_summary
    from cofact_sim.libero_runner import EpisodeJob, RunConfig, run_jobs, run_jobs_on_ray
    from cofact_sim.libero_setup import RenderBackendError, check_render_backend

    try:
        check_render_backend()
        suite, families, specs, tasks, task_ids = plan_conditions(args)
    except (RenderBackendError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    probe = connect_or_report(args, prog)  # fail early and clearly when nothing listens
    if probe is None:
        return 2
    server_meta = probe.metadata
    probe.close()
    cofact = params_or_report(args, server_meta, prog)  # a mode the server lacks fails here, not per episode
    if cofact is None:
        return 2
    cfg = RunConfig(suite=suite, host=args.host, port=args.port, transport=args.transport,
                    api_key=args.api_key, replan_steps=args.replan_steps, seed=args.seed, max_steps=args.max_steps,
                    cofact=cofact, video_dir=args.video_dir, connect_timeout_s=args.wait_s)
    settings = {"suite": suite, "checkpoint": server_meta.get("checkpoint"), **applied_defaults(cofact, server_meta),
                "max_steps": cfg.step_limit, "replan_steps": args.replan_steps, "seed": args.seed}
    try:
        log = EpisodeLog(Path(args.out), settings)
    except SettingsMismatch as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2

    conditions = [(None, f) for f in families] + [(s, None) for s in specs] or [(None, None)]
    done = log.done(retry_errors=args.retry_errors)
    jobs = [EpisodeJob(t, e, spec, family) for spec, family in conditions for t in task_ids
            for e in range(args.episodes)]
    todo = [j for j in jobs if (j.condition, j.task_id, j.episode) not in done]
    (Path(args.out) / "run.json").write_text(json.dumps({**recordable_run(args, sys.argv[1:]), "server": server_meta},
                                                        indent=2, default=str))
    where = "Ray" if args.ray else f"{args.workers} worker(s)"
    print(f"LIBERO-{args.suite}: {len(jobs)} episodes ({len(task_ids)} tasks x {args.episodes} x "
          f"{len(conditions)} condition(s)), {len(jobs) - len(todo)} already in {log.path}, {len(todo)} to run "
          f"on {where}", flush=True)
    wanted = [(j.condition, j.task_id, j.episode) for j in jobs]
    successes = sum(1 for r in log.latest(wanted) if r["status"] == "success")
    finished = len(jobs) - len(todo)
    bar = tqdm(total=len(jobs), initial=finished, unit="ep", dynamic_ncols=True)

    def on_progress(condition: str, task_id: int, episode: int, steps: int, limit: int) -> None:
        bar.set_postfix_str(f"{condition} task {task_id} ep {episode}: step {steps}/{limit}")

    def on_record(record: dict) -> None:
        nonlocal successes, finished
        record.setdefault("task", tasks[record.get("pro")][record["task_id"]].instruction)
        record.setdefault("suite", suite)
        record.setdefault("steps", 0)
        log.append(record)
        finished += 1
        successes += record["status"] == "success"
        bar.update(1)
        bar.set_postfix_str(f"success {successes / finished:.0%}, last {record['status']}")

    t0 = time.perf_counter()
    try:
        if args.ray:
            run_jobs_on_ray(cfg, todo, args.workers if args.workers > 1 else None, on_record, args.ray_address)
        else:
            run_jobs(cfg, todo, args.workers, on_record, on_progress)
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {finished} of {len(jobs)} episodes are in {log.path}; rerun the same command to "
              f"resume", file=sys.stderr)
        return 130
    finally:
        bar.close()
    records = log.latest(wanted)
    summary = write_summary(Path(args.out), records, f"LIBERO-{suite}", server_meta.get("checkpoint"))
    print(summary_table(summary))
    print(f"wrote {log.path}, {Path(args.out) / 'summary.json'} and {Path(args.out) / 'success_per_task.png'} "
          f"({time.perf_counter() - t0:.0f} s)")
    if all_errors(records):
        print(f"{prog}: every episode failed to run (first: {records[0].get('error')}); rerun with --retry-errors "
              f"once the cause is fixed", file=sys.stderr)
        return 1
    return 0
