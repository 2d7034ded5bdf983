"""LIBERO (and LIBERO-Pro's variants, and the project's --perturb approximations) as a simulator on the one
evaluation driver (cofact_sim.evaluation). One episode is a runtime Environment with openpi's conventions
(libero_env.py): reset sets the benchmark's initial state, applies the scene perturbation and lets objects
settle for the wait steps; each observation is the two cameras (perturbed) and the 8-dim state under the
server's wire keys; the episode is done, and a success, when the task's goal holds. Episodes run in
spawned processes (MuJoCo's GL contexts), each keeping the scene of the task it last ran."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cofact_client.metadata import ServerMetadata
from cofact_sim import evaluation
from cofact_sim import libero_conventions as le
from cofact_sim.evaluation_settings import Evaluation
from cofact_sim.libero_cli import LiberoOptions
from cofact_sim.perturbations import PerturbationSpec, apply_to_image, apply_to_prompt, apply_to_scene, episode_rng
from cofact_sim.simulator import EpisodeSpec, SimulatorEnvironment, noise_seed

UNPERTURBED = "none"
PRO_CONDITION_PREFIX = "pro:"
PLUS_CONDITION_PREFIX = "plus:"
OVERRIDE_CONDITION = "override"


@dataclass(frozen=True)
class Condition:
    """One row of the summary: the original suite, a LIBERO-Pro family, a LIBERO-Plus dimension (its tasks by
    name, one episode each), or a --perturb approximation."""
    pro: str | None = None
    perturbation: PerturbationSpec | None = None
    plus: str | None = None
    plus_tasks: tuple[str, ...] = ()
    override: tuple[tuple[int, int], ...] = ()  # the vision-override split's (scene task, named task) pairs

    @property
    def source(self) -> str | None:
        """Where its tasks come from: None (the suite), a LIBERO-Pro family, "plus:<dimension>" or "override"."""
        if self.override:
            return OVERRIDE_CONDITION
        return f"{PLUS_CONDITION_PREFIX}{self.plus}" if self.plus else self.pro

    @property
    def label(self) -> str:
        if self.override:
            return OVERRIDE_CONDITION
        if self.plus is not None:
            return f"{PLUS_CONDITION_PREFIX}{self.plus}"
        if self.pro is not None:
            return f"{PRO_CONDITION_PREFIX}{self.pro}"
        return UNPERTURBED if self.perturbation is None else self.perturbation.label


@dataclass(frozen=True)
class LiberoSetup:
    """What every episode of a run shares (picklable: it travels to the worker processes and Ray tasks)."""
    suite: str
    conditions: tuple[Condition, ...]
    task_ids: tuple[int, ...]
    instructions: dict[tuple[str | None, int], str]  # (condition's source, task id) -> the task's instruction
    step_limit: int
    image_keys: tuple[str, ...]  # the agent view's wire key, then the wrist camera's (if the server takes one)
    state_key: str
    prompt_key: str
    video_dir: str | None = None

    def condition(self, label: str) -> Condition:
        return next(c for c in self.conditions if c.label == label)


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


class SceneKeeper:
    """A worker's LIBERO state: the suites it has loaded and the scene of the task it last ran (episodes
    come sorted by task, so consecutive ones mostly reuse it)."""

    def __init__(self, suite: str, seed: int):
        le.seed_globally(seed)  # once per process before any environment, as openpi's main.py does
        self.suite, self.seed = suite, seed
        self._suites: dict = {}  # condition source -> its tasks
        self._env, self._env_task = None, None

    def task(self, condition: Condition, task_id: int):
        if condition.plus is not None:
            from cofact_sim import libero_plus

            return libero_plus.load_task(self.suite, condition.plus_tasks[task_id])
        if condition.override:
            from cofact_sim import libero_override

            if OVERRIDE_CONDITION not in self._suites:
                base = self._suite(None)
                self._suites[OVERRIDE_CONDITION] = {
                    t: libero_override.override_task(base[t], base[n]) for t, n in condition.override}
            return self._suites[OVERRIDE_CONDITION][task_id]
        return self._suite(condition.pro)[task_id]

    def _suite(self, pro: str | None) -> list[le.LiberoTask]:
        if pro not in self._suites:
            self._suites[pro] = le.load_suite(self.suite, pro)
        return self._suites[pro]

    def env_for(self, task):
        key = (task.pro, task.task_id, getattr(task, "override_of", None))
        if self._env_task != key:
            self.close()
            if isinstance(task, le.LiberoTask):
                env = le.make_env(task, self.seed)
            else:
                from cofact_sim import libero_plus

                env = libero_plus.make_env(task, self.seed, le.RENDER_SIZE)
            self._env, self._env_task = env, key
        return self._env

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env, self._env_task = None, None


class LiberoEnvironment(SimulatorEnvironment):
    name = "libero"
    help = "evaluate on LIBERO (robosuite, headless)"
    default_out = "out/libero"
    pool = "processes"
    workers_help = "parallel environment processes, each its own connection"
    episodes_help = "episodes per task (the benchmark has 50 initial states)"
    seed_help = "environment, global NumPy, perturbation and per-request noise seed (openpi: 7)"
    smoothness_dims = 7  # the end-effector delta (6) and the gripper: LIBERO's action, velocity-like
    jerk_order = 2
    Options = LiberoOptions

    # ---------------------------------------------------------------- the run
    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        from cofact_sim.libero_cli import add_libero_arguments

        add_libero_arguments(p)

    @classmethod
    def check(cls, evaluation: Evaluation) -> None:
        from cofact_sim.libero_cli import plan_conditions
        from cofact_sim.libero_setup import RenderBackendError, check_render_backend

        try:
            check_render_backend()
        except RenderBackendError as exc:
            raise ValueError(str(exc)) from None
        plan_conditions(evaluation.options, evaluation.seed)

    @classmethod
    def prepare(cls, evaluation: Evaluation, meta: ServerMetadata) -> LiberoSetup:
        from cofact_sim.libero_cli import plan_conditions, wire_keys

        keys, options = wire_keys(meta), evaluation.options
        plan = plan_conditions(options, evaluation.seed)
        conditions = tuple(Condition(pro=f) for f in plan.families) + tuple(
            Condition(perturbation=s) for s in plan.specs) + tuple(
            Condition(plus=d, plus_tasks=tuple(names)) for d, names in plan.plus.items()) + (
            (Condition(override=plan.override),) if plan.override else ()) or (Condition(),)
        instructions = {(pro, t.task_id): t.instruction for pro, tasks in plan.tasks.items() for t in tasks}
        if plan.plus:
            from cofact_sim import libero_plus

            instructions |= {(f"{PLUS_CONDITION_PREFIX}{d}", i): libero_plus.instruction(plan.suite, name)
                             for d, names in plan.plus.items() for i, name in enumerate(names)}
        return LiberoSetup(plan.suite, conditions, tuple(plan.task_ids), instructions,
                           options.max_steps if options.max_steps is not None else le.MAX_STEPS[plan.suite],
                           keys["image_keys"], keys["state_key"], keys["prompt_key"], options.video_dir)

    @classmethod
    def settings(cls, setup: LiberoSetup) -> dict[str, Any]:
        out = {"suite": setup.suite, "max_steps": setup.step_limit}
        plus = {c.plus: list(c.plus_tasks) for c in setup.conditions if c.plus}
        if plus:  # the sampled tasks by name: a resume with another sample or seed is refused
            out["plus"] = plus
        return out

    @classmethod
    def episodes(cls, evaluation: Evaluation, setup: LiberoSetup) -> list[EpisodeSpec]:
        """Each task's episodes; a LIBERO-Plus task runs once, as the benchmark's protocol does."""
        return [EpisodeSpec(c.label, t, e) for c in setup.conditions
                for t in (range(len(c.plus_tasks)) if c.plus else setup.task_ids)
                for e in range(1 if c.plus else evaluation.episodes)]

    @classmethod
    def title(cls, setup: LiberoSetup) -> str:
        return f"LIBERO-{setup.suite}"

    @classmethod
    def report(cls, setup: LiberoSetup, out: Path, records: list[dict[str, Any]],
               summary: dict[str, Any]) -> str | None:
        """LIBERO-Plus runs: the table in the paper's table 2 shape (summary.json's "table2", table2.png)."""
        if not any(c.plus for c in setup.conditions):
            return None
        from cofact_sim import libero_plus_report

        t = libero_plus_report.table(libero_plus_report.with_rows([r for r in records if r.get("plus")], out))
        summary["table2"] = t
        return libero_plus_report.write(t, out)

    @classmethod
    def describe(cls, setup: LiberoSetup, spec: EpisodeSpec) -> dict[str, Any]:
        condition = setup.condition(spec.condition)
        p = condition.perturbation
        out = {"suite": setup.suite, "pro": condition.pro,
               "task": setup.instructions[(condition.source, spec.task_id)],
               "perturbation": p.category if p else None, "severity": p.severity if p else None}
        if condition.plus:
            out |= {"plus": condition.plus, "plus_task": condition.plus_tasks[spec.task_id]}
        if condition.override:  # the task whose instruction and goal the scene carries
            out["named_task"] = dict(condition.override)[spec.task_id]
        return out

    @classmethod
    def open_worker(cls, setup: LiberoSetup, evaluation: Evaluation) -> SceneKeeper:
        return SceneKeeper(setup.suite, evaluation.seed)

    @classmethod
    def close_worker(cls, state: SceneKeeper) -> None:
        state.close()

    @classmethod
    def create(cls, setup: LiberoSetup, spec: EpisodeSpec, meta: ServerMetadata, evaluation: Evaluation,
               state: SceneKeeper) -> LiberoEnvironment:
        condition = setup.condition(spec.condition)
        task = state.task(condition, spec.task_id)
        return cls(setup, spec, meta, evaluation.seed, state.env_for(task), task, condition.perturbation)

    # ---------------------------------------------------------------- one episode
    def __init__(self, setup: LiberoSetup, spec: EpisodeSpec, meta: ServerMetadata, seed: int, env, task,
                 perturbation: PerturbationSpec | None):
        """`task`: a LiberoTask, or a libero_plus.PlusTask (whose scene perturbs itself)."""
        super().__init__(setup, spec, meta, seed)
        self.env, self.task, self.episode, self.perturbation = env, task, spec.episode, perturbation
        # one generator per episode, drawn in a fixed order: the prompt, the scene, then the images step by step
        self.rng = episode_rng(seed, task.task_id, spec.episode, perturbation) if perturbation else None
        self._prompt = (apply_to_prompt(task.instruction, perturbation, self.rng) if perturbation
                        else task.instruction)
        self.frames: list[tuple[np.ndarray, np.ndarray]] | None = [] if setup.video_dir else None
        self.render: _Timed | None = None
        self._obs: dict | None = None
        self._done = False

    @property
    def max_steps(self) -> int:
        return self.setup.step_limit

    @property
    def prompt(self) -> str:
        return self._prompt

    def reset(self) -> None:
        self.env.reset()
        self._obs = self.env.set_init_state(self.task.init_states[self.episode % len(self.task.init_states)])
        if self.perturbation:
            apply_to_scene(self.env, self.perturbation, self.rng)
        self.render = _Timed(self.env.env.sim.render)
        self.env.env.sim.render = self.render
        for _ in range(le.NUM_WAIT_STEPS):  # let objects settle, as openpi does
            self._obs, _, _, _ = self.env.step(le.WAIT_ACTION)

    def observation(self) -> dict[str, Any]:
        agent, wrist = le.camera_images(self._obs)
        if self.perturbation:
            agent = apply_to_image(agent, self.perturbation, self.rng)
            wrist = apply_to_image(wrist, self.perturbation, self.rng)
        if self.frames is not None:
            self.frames.append((agent, wrist))
        obs = dict(zip(self.setup.image_keys, (agent, wrist)))
        obs[self.setup.state_key] = le.robot_state(self._obs)
        obs[self.setup.prompt_key] = str(self._prompt)
        return obs

    def request_kwargs(self, step: int) -> dict[str, Any]:
        return {"seed": request_seed(self.seed, self.spec.task_id, self.episode, step)}

    def apply_action(self, action: np.ndarray | None) -> None:
        self._obs, _, self._done, _ = self.env.step(np.asarray(action).tolist())

    def done(self) -> bool:
        return bool(self._done)

    def success(self) -> bool:
        return bool(self._done)

    def record(self) -> dict[str, Any]:
        out = {"render_s": self.render.seconds if self.render else 0.0}
        if not isinstance(self.task, le.LiberoTask):  # LIBERO-Plus: the robot says the robot dimension's pose
            out["robot"] = self.env.env.robots[0].name
        elif self.task.scene_goal:  # the override split: whether the policy did the scene's own task instead
            from cofact_sim.libero_override import goal_holds

            out["scene_task_done"] = goal_holds(self.env, self.task.scene_goal)
        return out

    def finish(self, record: dict[str, Any]) -> None:
        if not (self.setup.video_dir and self.frames):
            return
        from cofact_sim.video import annotate, write_mp4

        spec = self.spec
        name = (f"{self.setup.suite}_task{spec.task_id:02d}_ep{spec.episode:03d}_"
                f"{spec.condition.replace(':', '-')}.mp4")
        outcome = f"{record['status']} after {record['steps']} steps" + (f" ({record['error']})" if record["error"]
                                                                          else "")
        write_mp4(Path(self.setup.video_dir) / name, annotate(self.frames, self._prompt, outcome))
        record["video"] = str(Path(self.setup.video_dir) / name)
        first = Path(self.setup.video_dir) / name.replace(".mp4", "_first.png")  # the first agent view sent
        from PIL import Image

        Image.fromarray(self.frames[0][0]).save(first, optimize=True)
        record["first_image"] = str(first)


def request_seed(seed: int, task_id: int, episode: int, step: int) -> int:
    """The flow-matching noise seed of one request, from the task, episode and step alone: every intervention and
    condition run on an episode meets the same noise at the same step (their differences are paired on the noise as
    well as the initial state), and an episode reruns the same whichever worker runs it (to the sums' rounding
    when the server batches it with others)."""
    return noise_seed(seed, task_id, episode, step)


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """The entry point: `cofact-client libero`."""
    return evaluation.add_subcommand(subparsers, LiberoEnvironment)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Every flag of `cofact-client libero` (LIBERO's own and the evaluation's)."""
    evaluation.add_evaluation_arguments(p, LiberoEnvironment)
