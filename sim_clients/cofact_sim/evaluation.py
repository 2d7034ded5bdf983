"""A simulator's evaluation through the server, for any SimulatorEnvironment: check the server and the
flags, open the resumable log, run the episodes left on threads (each its own connection) or as Ray
tasks, and write the summary. Only this process writes the log."""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from cofact_client.metadata import ServerMetadata
from cofact_sim.simulator import EpisodeSpec, SimulatorEnvironment


def add_evaluation_arguments(p: argparse.ArgumentParser, cls: type[SimulatorEnvironment]) -> None:
    from cofact_client import cli_args

    p.formatter_class = cli_args.DefaultsHelpFormatter
    cls.add_arguments(p)
    cli_args.add_pool_arguments(p, "concurrent episodes, each its own connection")
    cli_args.add_connection_arguments(p)
    cli_args.add_intervention_arguments(p)
    cli_args.add_chunking_arguments(p)
    cli_args.add_output_arguments(p, cls.default_out)


def run_settings(args: argparse.Namespace, meta: ServerMetadata, cofact: dict[str, Any],
                 extra: dict[str, Any]) -> dict[str, Any]:
    """What decides a run's results; a resume must match them. The simulated delay and --rtc only when set,
    so logs written before they existed still resume."""
    from cofact_client.cli_args import applied_defaults

    out = {"checkpoint": meta.checkpoint, **applied_defaults(cofact, meta), **extra,
           "replan_steps": args.replan_steps, "seed": args.seed}
    if getattr(args, "simulated_delay_steps", 0):
        out["simulated_delay_steps"] = args.simulated_delay_steps
    if getattr(args, "rtc", False):
        out["rtc"] = True
    if getattr(args, "rtc_horizon", None) is not None:
        out["rtc_horizon"] = args.rtc_horizon
    return out


def run_episode(cls: type[SimulatorEnvironment], setup: Any, spec: EpisodeSpec, args: argparse.Namespace,
                meta: ServerMetadata, policy) -> dict[str, Any]:
    """One episode on the client runtime; returns its log record."""
    from cofact_client.cli_args import cofact_overrides
    from cofact_client.runtime import ChunkBroker, Runtime
    from cofact_sim.episodes import run_recorded

    env = cls(setup, spec, meta, args.seed)
    cofact = cofact_overrides(args)
    broker = ChunkBroker(policy, args.replan_steps, cofact=cofact, request_kwargs=env.request_kwargs,
                         delay_steps=getattr(args, "simulated_delay_steps", 0), send_rtc=getattr(args, "rtc", False),
                         rtc_horizon=getattr(args, "rtc_horizon", None))
    record = {"suite": cls.name, "task_id": spec.task_id, "task": cls.title(setup), "episode": spec.episode,
              "condition": spec.condition, "prompt": env.prompt, "seed": args.seed,
              **{k: cofact.get(k) for k in ("mode", "gamma", "beta")}}
    return run_recorded(Runtime(env, broker, env.max_steps), broker, record)


def _episode_as_ray_task(cls, setup, spec: EpisodeSpec, args, meta) -> dict[str, Any]:
    from cofact_client.cli_args import connect_from_args

    policy = connect_from_args(args)
    try:
        return run_episode(cls, setup, spec, args, meta, policy)
    finally:
        policy.close()


def _run_on_threads(cls, setup, jobs: list[EpisodeSpec], args, meta, on_record: Callable[[dict], None]) -> None:
    from cofact_client.cli_args import connect_from_args

    local, lock = threading.local(), threading.Lock()

    def one(spec: EpisodeSpec) -> None:
        if not hasattr(local, "policy"):
            local.policy = connect_from_args(args)
        record = run_episode(cls, setup, spec, args, meta, local.policy)
        with lock:
            on_record(record)

    with ThreadPoolExecutor(max(1, args.workers)) as pool:
        list(pool.map(one, jobs))


def _run_on_ray(cls, setup, jobs: list[EpisodeSpec], args, meta, on_record: Callable[[dict], None]) -> None:
    from cofact_sim.episodes import error_record
    from cofact_sim.ray_tasks import run_on_ray

    def failed(job_args: tuple, error: str) -> dict[str, Any]:
        spec = job_args[2]
        return error_record(spec.condition, spec.task_id, spec.episode, error, suite=cls.name, task=cls.title(setup))

    run_on_ray(_episode_as_ray_task, [(cls, setup, spec, args, meta) for spec in jobs],
               args.workers if args.workers > 1 else None, on_record, failed, args.ray_address)


def run(args: argparse.Namespace, cls: type[SimulatorEnvironment]) -> int:
    from tqdm import tqdm

    from cofact_client import cli_args
    from cofact_sim.episode_log import EpisodeLog, SettingsMismatch, all_errors, summary_table, write_summary

    prog = f"cofact-client {cls.name}"
    probe = cli_args.connect_or_report(args, prog)
    if probe is None:
        return 2
    meta = cli_args.metadata_or_report(probe, prog)
    probe.close()
    if meta is None:
        return 2
    cofact = cli_args.params_or_report(args, meta, prog)  # a mode the server lacks fails here, not per episode
    if cofact is None:
        return 2
    try:
        if problem := cli_args.chunking_problem(args, meta):
            raise ValueError(problem)
        setup = cls.prepare(args, meta)
        log = EpisodeLog(Path(args.out), run_settings(args, meta, cofact, cls.settings(setup)))
        specs = cls.episodes(args, setup)
    except (ValueError, SettingsMismatch) as exc:  # a flag that does not fit, or another run's --out
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    done = log.done(retry_errors=args.retry_errors)
    jobs = [s for s in specs if (s.condition, s.task_id, s.episode) not in done]
    conditions = list(dict.fromkeys(s.condition for s in specs))
    print(f"{cls.name}: {len(specs)} episodes ({', '.join(conditions)}), {len(specs) - len(jobs)} already in "
          f"{log.path}, {len(jobs)} to run on {args.workers} connection(s)", flush=True)
    bar = tqdm(total=len(jobs), unit="ep", dynamic_ncols=True)

    def on_record(record: dict[str, Any]) -> None:
        log.append(record)
        bar.update(1)

    try:
        (_run_on_ray if args.ray else _run_on_threads)(cls, setup, jobs, args, meta, on_record)
    except KeyboardInterrupt:
        print(f"\ninterrupted; rerun the same command to resume from {log.path}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    records = log.latest({(s.condition, s.task_id, s.episode) for s in specs})  # after --retry-errors: the last
    summary = write_summary(Path(args.out), records, cls.title(setup), meta.checkpoint)
    print(summary_table(summary))
    if all_errors(records):
        print(f"{prog}: every episode failed to run (first: {records[0].get('error')}); rerun with --retry-errors "
              "once the cause is fixed", file=sys.stderr)
        return 1
    return 0
