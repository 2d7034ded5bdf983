"""`cofact-client libero`: evaluate a served policy on LIBERO (robosuite, headless)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("libero", help="evaluate on LIBERO (robosuite, headless)", description=__doc__)
    add_arguments(p)
    p.set_defaults(run=run)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cofact_client import cli_args

    p.formatter_class = cli_args.DefaultsHelpFormatter
    p.add_argument("--suite", default="goal", help="spatial, object, goal, 10 or 90; openpi's names (libero_goal, "
                   "...) and LIBERO-Pro's (libero_goal_swap, ...) too")
    p.add_argument("--pro", default=None, metavar="FAMILIES",
                   help="LIBERO-Pro variants of the suite, each its own condition: comma-separated families "
                   "(lan, object, swap, task, with_mug, with_milk, with_yellow_book, ...) or all")
    p.add_argument("--tasks", default="all", help='task ids, e.g. "0,3,5" or "0-4", or "all"')
    p.add_argument("--max-steps", type=int, default=None, help="per-episode step limit (default: the suite's)")
    p.add_argument("--perturb", action="append", default=[], metavar="CATEGORY[:SEVERITY]",
                   help="camera, robot, language, light, background, noise, layout, or all (repeatable)")
    p.add_argument("--video-dir", default=None, help="write an MP4 per episode here")
    cli_args.add_pool_arguments(p, "parallel environment processes, each its own connection",
                                "episodes per task (the benchmark has 50 initial states)",
                                "environment, global NumPy and perturbation seed (openpi: 7)")
    cli_args.add_connection_arguments(p)
    cli_args.add_intervention_arguments(p)
    cli_args.add_chunking_arguments(p)
    cli_args.add_output_arguments(p, "out/libero")


def wire_keys(meta) -> dict:
    """RunConfig's wire keys from the server's metadata; a ValueError when LIBERO's two cameras cannot feed it."""
    if not 1 <= len(meta.image_keys) <= 2:
        raise ValueError(f"the server wants {len(meta.image_keys)} camera images ({', '.join(meta.image_keys)}); "
                         "LIBERO has two (agent view, wrist)")
    return {"image_keys": tuple(meta.image_keys), "state_key": meta.state_key, "prompt_key": meta.prompt_key}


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

    from cofact_client.cli_args import (
        chunking_problem,
        connect_or_report,
        metadata_or_report,
        params_or_report,
        recordable_run,
    )
    from cofact_client.tls import tls_from_args
    from cofact_sim.episode_log import EpisodeLog, SettingsMismatch, all_errors, summary_table, write_summary
    from cofact_sim.evaluation import run_settings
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
    meta = metadata_or_report(probe, prog)
    probe.close()
    if meta is None:
        return 2
    cofact = params_or_report(args, meta, prog)  # a mode the server lacks fails here, not per episode
    if cofact is None:
        return 2
    try:
        if problem := chunking_problem(args, meta):
            raise ValueError(problem)
        keys, tls = wire_keys(meta), tls_from_args(args)
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    cfg = RunConfig(suite=suite, host=args.host, port=args.port, transport=args.transport,
                    api_key=args.api_key, replan_steps=args.replan_steps, seed=args.seed, max_steps=args.max_steps,
                    cofact=cofact, video_dir=args.video_dir, connect_timeout_s=args.wait_s,
                    delay_steps=args.simulated_delay_steps, rtc=args.rtc, rtc_horizon=args.rtc_horizon, tls=tls, **keys)
    settings = run_settings(args, meta, cofact, {"suite": suite, "max_steps": cfg.step_limit})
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
    run_record = {**recordable_run(args, sys.argv[1:]), "server": meta.to_wire()}
    (Path(args.out) / "run.json").write_text(json.dumps(run_record,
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
    summary = write_summary(Path(args.out), records, f"LIBERO-{suite}", meta.checkpoint)
    print(summary_table(summary))
    print(f"wrote {log.path}, {Path(args.out) / 'summary.json'} and {Path(args.out) / 'success_per_task.png'} "
          f"({time.perf_counter() - t0:.0f} s)")
    if all_errors(records):
        print(f"{prog}: every episode failed to run (first: {records[0].get('error')}); rerun with --retry-errors "
              f"once the cause is fixed", file=sys.stderr)
        return 1
    return 0
