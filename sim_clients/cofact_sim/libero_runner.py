"""Running LIBERO episodes against a policy server: one episode, and a resumable pool of them."""

from __future__ import annotations

import multiprocessing as mp
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cofact_sim import libero_env as le
from cofact_sim.perturbations import (
    PerturbationSpec,
    apply_to_image,
    apply_to_prompt,
    apply_to_scene,
    episode_rng,
)

UNPERTURBED = "none"


@dataclass(frozen=True)
class RunConfig:
    suite: str = "goal"
    host: str = "127.0.0.1"
    port: int | None = None
    transport: str = "ws"
    api_key: str | None = None
    replan_steps: int = 5
    seed: int = le.DEFAULT_SEED
    max_steps: int | None = None  # None: the suite's own limit
    cofact: dict[str, Any] = field(default_factory=dict)  # mode/gamma/beta; empty: server defaults
    video_dir: str | None = None
    connect_timeout_s: float = 60.0
    recv_timeout_s: float = 60.0

    @property
    def step_limit(self) -> int:
        return self.max_steps if self.max_steps is not None else le.MAX_STEPS[self.suite]


@dataclass(frozen=True)
class EpisodeJob:
    task_id: int
    episode: int
    perturbation: PerturbationSpec | None

    @property
    def condition(self) -> str:
        return UNPERTURBED if self.perturbation is None else self.perturbation.label


class _Timed:
    """Wraps sim.render to measure the time spent rendering cameras inside env.step."""

    def __init__(self, fn: Callable):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def run_episode(env, task: le.LiberoTask, job: EpisodeJob, policy, cfg: RunConfig) -> dict[str, Any]:
    """One episode with openpi's conventions; returns its log record (status success/failure/error)."""
    t_start = time.perf_counter()
    spec = job.perturbation
    rng = episode_rng(cfg.seed, job.task_id, job.episode, spec) if spec else None
    prompt = apply_to_prompt(task.instruction, spec, rng) if spec else task.instruction
    record: dict[str, Any] = {
        "suite": cfg.suite, "task_id": job.task_id, "task": task.instruction, "episode": job.episode,
        "condition": job.condition, "perturbation": spec.category if spec else None,
        "severity": spec.severity if spec else None, "prompt": prompt, "seed": cfg.seed,
        "mode": cfg.cofact.get("mode"), "gamma": cfg.cofact.get("gamma"), "beta": cfg.cofact.get("beta"),
    }
    env.reset()
    obs = env.set_init_state(task.init_states[job.episode % len(task.init_states)])
    if spec:
        apply_to_scene(env, spec, rng)
    render = _Timed(env.env.sim.render)
    env.env.sim.render = render
    plan: deque = deque()
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    policy_s, steps, done, status, error = 0.0, 0, False, "failure", None
    try:
        for t in range(cfg.step_limit + le.NUM_WAIT_STEPS):
            if t < le.NUM_WAIT_STEPS:  # let objects settle, as openpi does
                obs, _, done, _ = env.step(le.WAIT_ACTION)
                continue
            agent, wrist = le.camera_images(obs)
            if spec:
                agent, wrist = apply_to_image(agent, spec, rng), apply_to_image(wrist, spec, rng)
            if cfg.video_dir:
                frames.append((agent, wrist))
            if not plan:
                t0 = time.perf_counter()
                reply = policy.infer(le.policy_observation(agent, wrist, le.robot_state(obs), prompt), **cfg.cofact)
                policy_s += time.perf_counter() - t0
                plan.extend(np.asarray(reply["actions"])[: cfg.replan_steps])
            obs, _, done, _ = env.step(plan.popleft().tolist())
            steps += 1
            if done:
                status = "success"
                break
    except Exception as exc:  # noqa: BLE001  (the policy call failed after the client's retries)
        status, error = "error", f"{type(exc).__name__}: {exc}"
    wall = time.perf_counter() - t_start
    record.update(status=status, success=status == "success", steps=steps, wall_s=wall, policy_s=policy_s,
                  render_s=render.seconds, error=error)
    if cfg.video_dir and frames:
        from cofact_sim.video import annotate, write_mp4

        name = f"{cfg.suite}_task{job.task_id:02d}_ep{job.episode:03d}_{job.condition.replace(':', '-')}.mp4"
        outcome = f"{status} after {steps} steps" + (f" ({error})" if error else "")
        write_mp4(Path(cfg.video_dir) / name, annotate(frames, prompt, outcome))
        record["video"] = str(Path(cfg.video_dir) / name)
    return record


class EpisodeWorker:
    """Owns one policy connection and the environment of the task it last ran."""

    def __init__(self, cfg: RunConfig):
        from cofact_client import connect

        self.cfg = cfg
        self.tasks = {t.task_id: t for t in le.load_suite(cfg.suite)}
        self.policy = connect(cfg.host, cfg.port, cfg.transport, api_key=cfg.api_key,
                              connect_timeout_s=cfg.connect_timeout_s, recv_timeout_s=cfg.recv_timeout_s)
        self._env, self._env_task = None, None

    def run(self, job: EpisodeJob) -> dict[str, Any]:
        if self._env_task != job.task_id:
            self.close_env()
            self._env, self._env_task = le.make_env(self.tasks[job.task_id], self.cfg.seed), job.task_id
        return run_episode(self._env, self.tasks[job.task_id], job, self.policy, self.cfg)

    def close_env(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def close(self) -> None:
        self.close_env()
        self.policy.close()


_worker: EpisodeWorker | None = None


def _init_worker(cfg: RunConfig) -> None:
    global _worker
    _worker = EpisodeWorker(cfg)


def _run_in_worker(job: EpisodeJob) -> dict[str, Any]:
    try:
        return _worker.run(job)
    except Exception:  # an environment failure: report it, keep the pool alive
        return {"task_id": job.task_id, "episode": job.episode, "condition": job.condition, "status": "error",
                "success": False, "error": traceback.format_exc(limit=3)}


def run_jobs(cfg: RunConfig, jobs: list[EpisodeJob], workers: int, on_record: Callable[[dict], None]) -> None:
    """Run jobs on `workers` processes (each its own environment and connection); on_record is
    called in this process as each episode finishes, in completion order."""
    if workers <= 1:
        worker = EpisodeWorker(cfg)
        try:
            for job in jobs:
                on_record(worker.run(job))
        finally:
            worker.close()
        return
    # spawn: MuJoCo's GL contexts do not survive fork
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=(cfg,)) as pool:
        # jobs are sorted by task, so consecutive jobs on a worker mostly reuse its environment
        pending = {pool.submit(_run_in_worker, job) for job in jobs}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    on_record(fut.result())
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            raise


def _episode_as_ray_task(cfg: RunConfig, job: EpisodeJob) -> dict[str, Any]:
    """One Ray task: its own environment and its own connection to the server."""
    worker = EpisodeWorker(cfg)
    try:
        return worker.run(job)
    finally:
        worker.close()


def run_jobs_on_ray(cfg: RunConfig, jobs: list[EpisodeJob], max_in_flight: int | None,
                    on_record: Callable[[dict], None], address: str | None = None) -> None:
    """Episodes as Ray tasks across the cluster, each its own environment and connection."""
    from cofact_sim.ray_tasks import run_on_ray

    def error_record(job_args: tuple, error: str) -> dict[str, Any]:
        job = job_args[1]
        return {"task_id": job.task_id, "episode": job.episode, "condition": job.condition, "status": "error",
                "success": False, "error": error}

    run_on_ray(_episode_as_ray_task, [(cfg, job) for job in jobs], max_in_flight, on_record, error_record, address)
