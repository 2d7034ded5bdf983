"""`cofact-client reach`: closed-loop evaluation in the confounded reaching world through the server.

Observations follow the server's metadata: the top-down image goes to every image key (resized with
padding to the checkpoint's resolution) and the gripper position, zero-padded, is the state; the first
two action dimensions are the gripper's move. Splits are reported as conditions in the summary.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    from cofact_client.cli_args import DefaultsHelpFormatter
    from cofact_sim.reach_world import ACTION_SPACES, CONFOUNDERS, LAYOUTS, SPLITS

    p.formatter_class = DefaultsHelpFormatter

    p.add_argument("--split", action="append", default=None, choices=[s for s in SPLITS if s != "train"],
                   help="evaluation split (repeatable; default: conflict)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per split")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--transport", default="ws", choices=["ws", "grpc"])
    p.add_argument("--api-key", default=None)
    p.add_argument("--workers", type=int, default=1, help="concurrent episodes, each its own connection")
    p.add_argument("--mode", default=None)
    p.add_argument("--gamma", type=float, default=None)
    p.add_argument("--beta", type=float, default=None)
    p.add_argument("--replan-steps", type=int, default=5)
    p.add_argument("--seed", type=int, default=7)
    # The world: by default the one the checkpoint was trained on (its metadata's "trained_on"), else
    # WorldConfig's defaults; each flag overrides one setting.
    p.add_argument("--n-objects", type=int, default=None)
    p.add_argument("--confounder", default=None, choices=CONFOUNDERS)
    p.add_argument("--salience", type=float, default=None)
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--action-space", default=None, choices=ACTION_SPACES)
    p.add_argument("--n-colours", type=int, default=None)
    p.add_argument("--layout", default=None, choices=LAYOUTS)
    p.add_argument("--colour-and-shape", action="store_true", default=None,
                   help='instructions like "move to the red square"')
    p.add_argument("--out", default="out/reach", help="episode log (resumed when the settings match)")
    p.add_argument("--retry-errors", action="store_true",
                   help="on resume, run again the episodes that ended in an error")
    p.add_argument("--wait-s", type=float, default=60.0)
    p.add_argument("--ray", action="store_true", help="run episodes as Ray tasks (each its own connection)")
    p.add_argument("--ray-address", default=None, help='Ray cluster ("auto": a running one; default: local)')


def _observation(scene, world, meta: dict[str, Any]) -> dict[str, Any]:
    from cofact_client.image_tools import resize_with_pad
    from cofact_sim.reach_world import render

    size = int(meta.get("image_resolution", [world.image_size])[0])
    image = resize_with_pad(render(scene, world), size, size)
    keys = [k for k in meta.get("observation_keys", {"observation/image": "", "observation/state": ""})
            if k != "prompt"]
    state_key = next((k for k in keys if "state" in k), "observation/state")
    state = np.zeros(int(meta.get("state_dim", 2)), np.float32)
    state[:2] = scene.gripper
    obs = {k: image for k in keys if k != state_key}
    obs[state_key] = state
    obs["prompt"] = scene.instruction
    return obs


def request_seed(seed: int, split: str, episode: int, step: int) -> int:
    """The noise seed of one request, from the episode and step alone: every intervention evaluated on an
    episode meets the same scene and the same noise at the same step, so their differences are paired."""
    from cofact_sim.reach_world import SPLITS

    return int(np.random.SeedSequence([seed, SPLITS.index(split), episode, step]).generate_state(1)[0])


def run_episode(policy, world, split: str, episode: int, args, meta: dict[str, Any]) -> dict[str, Any]:
    from cofact_client.cli_args import cofact_overrides
    from cofact_sim.reach_world import sample_scene, step, success

    rng = np.random.default_rng([args.seed, ("aligned", "conflict", "ood", "paraphrase").index(split), episode])
    scene = sample_scene(world, split, rng)
    cofact = cofact_overrides(args)
    record: dict[str, Any] = {"suite": "reach", "task_id": 0, "task": f"reach ({world.confounder} confounder)",
                              "episode": episode, "condition": split, "prompt": scene.instruction, "seed": args.seed,
                              "mode": cofact.get("mode"), "gamma": cofact.get("gamma"), "beta": cofact.get("beta")}
    t0 = time.perf_counter()
    try:
        while scene.steps < world.max_steps:
            seed = request_seed(args.seed, split, episode, scene.steps)
            reply = policy.infer(_observation(scene, world, meta), **cofact, seed=seed)
            # what the server applied (its defaults fill what the command line left out)
            record.update({k: reply.get("cofact", {}).get(k, record[k]) for k in ("mode", "gamma", "beta")})
            chunk = np.asarray(reply["actions"])
            for action in chunk[: args.replan_steps]:
                step(scene, action, world)
                if scene.steps >= world.max_steps:
                    break
        status = "success" if success(scene, world) else "failure"
        error = None
    except Exception as exc:  # noqa: BLE001  (the policy call failed after the client's retry)
        status, error = "error", f"{type(exc).__name__}: {exc}"
    record.update(status=status, success=status == "success", steps=scene.steps, wall_s=time.perf_counter() - t0,
                  error=error, target_is_dominant=scene.target == scene.dominant,
                  final_distance=float(np.linalg.norm(scene.gripper - scene.target_object.position)),
                  ended_on_dominant=bool(np.linalg.norm(scene.gripper - scene.objects[scene.dominant].position)
                                         <= world.success_radius))
    return record


def _episode_as_ray_task(world, split: str, episode: int, args, meta: dict[str, Any]) -> dict[str, Any]:
    from cofact_client import connect

    policy = connect(args.host, args.port, args.transport, api_key=args.api_key, connect_timeout_s=args.wait_s)
    try:
        return run_episode(policy, world, split, episode, args, meta)
    finally:
        policy.close()


def _run_on_ray(jobs, world, args, meta, on_record) -> None:
    """Episodes as Ray tasks, each its own connection; only this process writes the log."""
    from cofact_sim.ray_tasks import run_on_ray

    def error_record(job_args: tuple, error: str) -> dict[str, Any]:
        _, split, episode, _, _ = job_args
        return {"suite": "reach", "task_id": 0, "task": f"reach ({world.confounder} confounder)", "episode": episode,
                "condition": split, "status": "error", "success": False, "steps": 0, "error": error}

    run_on_ray(_episode_as_ray_task, [(world, split, episode, args, meta) for split, episode in jobs],
               args.workers if args.workers > 1 else None, on_record, error_record, args.ray_address)


def world_for(meta: dict[str, Any], args: argparse.Namespace):
    """The checkpoint's training world (from the server's metadata) with the command line's overrides."""
    from cofact_sim.reach_world import WorldConfig, world_settings

    settings = world_settings((meta.get("trained_on") or {}).get("world"))
    flags = {"n_objects": args.n_objects, "confounder": args.confounder, "salience": args.salience,
             "image_size": args.image_size, "action_space": args.action_space, "n_colours": args.n_colours,
             "layout": args.layout,
             "colour_only": None if args.colour_and_shape is None else not args.colour_and_shape}
    settings.update({k: v for k, v in flags.items() if v is not None})
    return WorldConfig(**settings)


def run(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from tqdm import tqdm

    from cofact_client import connect
    from cofact_client.cli_args import applied_defaults, connect_or_report, params_or_report
    from cofact_sim.episode_log import EpisodeLog, SettingsMismatch, all_errors, summary_table, write_summary

    prog = "cofact-client reach"
    splits = args.split or ["conflict"]
    probe = connect_or_report(args, prog)
    if probe is None:
        return 2
    meta = probe.metadata
    probe.close()
    cofact = params_or_report(args, meta, prog)  # a mode the server lacks fails here, not in every episode
    if cofact is None:
        return 2
    try:
        world = world_for(meta, args)
        # a resume must not mix episodes of other settings (checkpoint, parameters, world, replanning, seed)
        log = EpisodeLog(Path(args.out), {"checkpoint": meta.get("checkpoint"), **applied_defaults(cofact, meta),
                                          "world": asdict(world), "replan_steps": args.replan_steps,
                                          "seed": args.seed})
    except (ValueError, SettingsMismatch) as exc:  # a world flag that does not fit, or another run's --out
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    done = log.done(retry_errors=args.retry_errors)
    jobs = [(s, e) for s in splits for e in range(args.episodes) if (s, 0, e) not in done]
    print(f"reach: {len(splits) * args.episodes} episodes ({', '.join(splits)}), {len(done)} already in {log.path}, "
          f"{len(jobs)} to run on {args.workers} connection(s)", flush=True)
    local = threading.local()
    lock = threading.Lock()
    bar = tqdm(total=len(jobs), unit="ep", dynamic_ncols=True)

    def one(job):
        if not hasattr(local, "policy"):
            local.policy = connect(args.host, args.port, args.transport, api_key=args.api_key,
                                   connect_timeout_s=args.wait_s)
        result = run_episode(local.policy, world, job[0], job[1], args, meta)
        with lock:
            record(result)
        return result

    def record(r: dict[str, Any]) -> None:
        log.append(r)
        bar.update(1)

    try:
        if args.ray:
            _run_on_ray(jobs, world, args, meta, record)
        else:
            with ThreadPoolExecutor(max(1, args.workers)) as pool:
                list(pool.map(one, jobs))
    except KeyboardInterrupt:
        print(f"\ninterrupted; rerun the same command to resume from {log.path}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    wanted = {(s, 0, e) for s in splits for e in range(args.episodes)}
    records = log.latest(wanted)  # after --retry-errors, an episode's last record counts
    summary = write_summary(Path(args.out), records, f"reach ({world.confounder} confounder)", meta.get("checkpoint"))
    print(summary_table(summary))
    if all_errors(records):
        print(f"{prog}: every episode failed to run (first: {records[0].get('error')}); rerun with --retry-errors "
              "once the cause is fixed", file=sys.stderr)
        return 1
    return 0
