"""Running LIBERO episodes against a policy server: one episode, and a resumable pool of them."""

from __future__ import annotations

import multiprocessing as mp
import queue
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cofact_client.runtime import ChunkBroker, Runtime
from cofact_sim import libero_env as le
from cofact_sim.episodes import error_record, run_recorded
from cofact_sim.libero_environment import LiberoEnvironment
from cofact_sim.perturbations import PerturbationSpec

UNPERTURBED = "none"
PRO_CONDITION_PREFIX = "pro:"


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
    delay_steps: int = 0  # simulated inference delay, in steps (the runtime's ChunkBroker)
    rtc: bool = False  # send real-time chunking inputs with every request that continues a chunk
    rtc_horizon: int | None = None  # guide only this many of the new chunk's actions (None: the whole overlap)
    tls: Any = None  # a cofact_client.tls.ClientTLS, or None
    # wire keys from the server's metadata: the agent view's, then the wrist camera's (openpi's by default)
    image_keys: tuple[str, ...] = ("observation/image", "observation/wrist_image")
    state_key: str = "observation/state"
    prompt_key: str = "prompt"

    @property
    def step_limit(self) -> int:
        return self.max_steps if self.max_steps is not None else le.MAX_STEPS[self.suite]


@dataclass(frozen=True)
class EpisodeJob:
    task_id: int
    episode: int
    perturbation: PerturbationSpec | None
    pro: str | None = None  # a LIBERO-Pro family: the task comes from that variant of the suite

    @property
    def condition(self) -> str:
        if self.pro is not None:
            return f"{PRO_CONDITION_PREFIX}{self.pro}"
        return UNPERTURBED if self.perturbation is None else self.perturbation.label


Progress = Callable[[EpisodeJob, int, int], None]  # (job, steps taken, step limit)


def run_episode(env, task: le.LiberoTask, job: EpisodeJob, policy, cfg: RunConfig,
                progress: Progress | None = None) -> dict[str, Any]:
    """One episode with openpi's conventions on the client runtime; returns its log record (status
    success/failure/error). The record's mode/gamma/beta are those the server applied (its replies'
    "cofact" map); `progress` hears the step count at each policy call."""
    spec = job.perturbation
    environment = LiberoEnvironment(env, task, job.episode, spec, cfg.seed, cfg.image_keys, cfg.state_key,
                                    cfg.prompt_key, keep_frames=bool(cfg.video_dir))
    broker = ChunkBroker(policy, cfg.replan_steps, cofact=cfg.cofact, delay_steps=cfg.delay_steps,
                         send_rtc=cfg.rtc, rtc_horizon=cfg.rtc_horizon,
                         on_request=(lambda step: progress(job, step, cfg.step_limit)) if progress else None)
    record: dict[str, Any] = {
        "suite": cfg.suite, "pro": job.pro, "task_id": job.task_id, "task": task.instruction,
        "episode": job.episode, "condition": job.condition, "perturbation": spec.category if spec else None,
        "severity": spec.severity if spec else None, "prompt": environment.prompt, "seed": cfg.seed,
        "requested": dict(cfg.cofact), "mode": None, "gamma": None, "beta": None,
    }
    run_recorded(Runtime(environment, broker, cfg.step_limit), broker, record)
    record["policy_s"] = broker.infer_s
    if cfg.video_dir and environment.frames:
        from cofact_sim.video import annotate, write_mp4

        name = f"{cfg.suite}_task{job.task_id:02d}_ep{job.episode:03d}_{job.condition.replace(':', '-')}.mp4"
        outcome = f"{record['status']} after {record['steps']} steps" + (f" ({record['error']})" if record["error"]
                                                                          else "")
        write_mp4(Path(cfg.video_dir) / name, annotate(environment.frames, environment.prompt, outcome))
        record["video"] = str(Path(cfg.video_dir) / name)
    return record


class EpisodeWorker:
    """Owns one policy connection and the environment of the task it last ran."""

    def __init__(self, cfg: RunConfig, progress: Progress | None = None):
        from cofact_client import connect

        le.seed_globally(cfg.seed)  # once per process before any environment, as openpi's main.py does
        self.cfg, self.progress = cfg, progress
        self._suites: dict[str | None, list[le.LiberoTask]] = {}
        self.policy = connect(cfg.host, cfg.port, cfg.transport, api_key=cfg.api_key,
                              connect_timeout_s=cfg.connect_timeout_s, recv_timeout_s=cfg.recv_timeout_s, tls=cfg.tls)
        self._env, self._env_task = None, None

    def task(self, job: EpisodeJob) -> le.LiberoTask:
        """The job's task, from the original suite or from its LIBERO-Pro variant."""
        if job.pro not in self._suites:
            self._suites[job.pro] = le.load_suite(self.cfg.suite, job.pro)
        return self._suites[job.pro][job.task_id]

    def run(self, job: EpisodeJob) -> dict[str, Any]:
        task = self.task(job)
        if self._env_task != (job.pro, job.task_id):
            self.close_env()
            self._env, self._env_task = le.make_env(task, self.cfg.seed), (job.pro, job.task_id)
        return run_episode(self._env, task, job, self.policy, self.cfg, self.progress)

    def close_env(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def close(self) -> None:
        self.close_env()
        self.policy.close()


_worker: EpisodeWorker | None = None


def _init_worker(cfg: RunConfig, steps_queue) -> None:
    global _worker

    def report(job: EpisodeJob, steps: int, limit: int) -> None:
        steps_queue.put((job.condition, job.task_id, job.episode, steps, limit))

    _worker = EpisodeWorker(cfg, report)


def _run_in_worker(job: EpisodeJob) -> dict[str, Any]:
    try:
        return _worker.run(job)
    except Exception:  # noqa: BLE001  (an environment failure: report it, keep the pool alive)
        return error_record(job.condition, job.task_id, job.episode, traceback.format_exc(limit=3), pro=job.pro)


def run_jobs(cfg: RunConfig, jobs: list[EpisodeJob], workers: int, on_record: Callable[[dict], None],
             on_progress: Callable[[str, int, int, int, int], None] | None = None) -> None:
    """Run jobs on `workers` processes (each its own environment and connection); on_record is
    called in this process as each episode finishes, in completion order; on_progress(condition,
    task_id, episode, steps, limit) as episodes advance."""
    if workers <= 1:
        report = (lambda job, steps, limit: on_progress(job.condition, job.task_id, job.episode, steps, limit)) \
            if on_progress else None
        worker = EpisodeWorker(cfg, report)
        try:
            for job in jobs:
                on_record(worker.run(job))
        finally:
            worker.close()
        return
    context = mp.get_context("spawn")  # spawn: MuJoCo's GL contexts do not survive fork
    steps_queue = context.Queue()
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                             initargs=(cfg, steps_queue)) as pool:
        # jobs are sorted by task, so consecutive jobs on a worker mostly reuse its environment
        pending = {pool.submit(_run_in_worker, job) for job in jobs}
        try:
            while pending:
                finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                _drain(steps_queue, on_progress)
                for fut in finished:
                    on_record(fut.result())
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            raise


def _drain(steps_queue, on_progress) -> None:
    """Hand the workers' step reports to on_progress (the latest ones matter; none may be waiting)."""
    while True:
        try:
            update = steps_queue.get_nowait()
        except queue.Empty:
            return
        if on_progress:
            on_progress(*update)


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

    def failed(job_args: tuple, error: str) -> dict[str, Any]:
        job = job_args[1]
        return error_record(job.condition, job.task_id, job.episode, error, pro=job.pro)

    run_on_ray(_episode_as_ray_task, [(cfg, job) for job in jobs], max_in_flight, on_record, failed, address)
