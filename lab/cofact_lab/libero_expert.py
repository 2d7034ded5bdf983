"""A scripted expert for LIBERO-object's "pick up the X and place it in the basket" tasks, from the
simulator's privileged state: the object's and the basket's extents from their MuJoCo geoms, the end
effector from the observation, OSC deltas and the gripper as the benchmark's 7-dim action.

It goes above the object, down to a grasp height taken from the object's own size (a can is gripped
around its middle, not at its base, which is the position the observation reports), closes, lifts, and
checks the grasp by the object having risen with the hand; a failed grasp is retried from above. Then it
carries the object over the basket, lowers it, opens and backs off until the task's own predicate holds.

    cofact-libero-expert --tasks 0,1 --episodes 10          # success per task with 95% Wilson intervals
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cofact_sim import libero_conventions as le

OPEN, CLOSE = -1.0, 1.0
POSITION_GAIN = 1.0 / 0.02  # OSC delta per metre of error: full speed beyond 2 cm
HOVER = 0.10  # above the object's top before descending
CARRY = 0.12  # the object's bottom above the basket's rim while carrying
CLOSE_STEPS = 12
RELEASE_STEPS = 10
MAX_ATTEMPTS = 3
GRASP_DEPTH = 0.035  # how far below the object's top the fingertips go (the fingers' pads are ~2 cm long)
CLEARANCE = 0.006  # the fingertips stay this far above the table
TOLERANCE = 0.008  # reached a waypoint (m)
HELD_RADIUS = 0.04  # an object lifted within this of the hand's axis is in the hand (m)


@dataclass
class Extent:
    """An axis-aligned box in the world: lower and upper corners (m)."""
    lo: np.ndarray
    hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo


def object_extent(env, name: str) -> Extent:
    """World bounding box of one scene object's collision geoms (its free body and everything under it)."""
    sim = env.env.sim
    model, data = sim.model, sim.data
    root = model.body_name2id(env.env.objects_dict[name].root_body)
    corners = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    for g in range(model.ngeom):
        if model.body_rootid[model.geom_bodyid[g]] != root or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        local = centre + signs * half
        corners.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    if not corners:
        raise ValueError(f"{name} has no collision geoms")
    pts = np.concatenate(corners)
    return Extent(pts.min(0), pts.max(0))


def task_objects(env) -> tuple[str, str]:
    """(object to pick, the basket) as the task's bddl names them (its objects of interest)."""
    names = list(env.env.obj_of_interest)
    basket = next(n for n in names if n.startswith("basket"))
    return next(n for n in names if n != basket), basket


class PickPlaceExpert:
    """One episode's state machine; `act(obs)` returns the next 7-dim action."""

    def __init__(self, env, max_attempts: int = MAX_ATTEMPTS):
        self.env = env
        self.obj, self.basket = task_objects(env)
        self.max_attempts = max_attempts
        self.phase, self.attempts, self.timer = "hover", 1, 0
        self.grip_offset = 0.0  # object bottom below the hand once grasped
        self.history: list[str] = []

    def _goto(self, eef: np.ndarray, target: np.ndarray, gripper: float) -> np.ndarray:
        delta = np.clip((target - eef) * POSITION_GAIN, -1.0, 1.0)
        return np.concatenate([delta, np.zeros(3), [gripper]])

    def _set(self, phase: str) -> None:
        self.phase, self.timer = phase, 0
        self.history.append(phase)

    def act(self, obs: dict) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
        obj = object_extent(self.env, self.obj)
        self.timer += 1
        grasp_z = max(obj.hi[2] - GRASP_DEPTH, obj.lo[2] + CLEARANCE + 0.01)
        above = np.array([*obj.centre[:2], obj.hi[2] + HOVER])
        if self.phase == "hover":
            if np.linalg.norm(above - eef) < TOLERANCE * 2 or self.timer > 60:
                self._set("descend")
            return self._goto(eef, above, OPEN)
        if self.phase == "descend":
            target = np.array([*obj.centre[:2], grasp_z])
            if np.linalg.norm(target - eef) < TOLERANCE or self.timer > 50:
                self._set("close")
            return self._goto(eef, target, OPEN)
        if self.phase == "close":
            if self.timer >= CLOSE_STEPS:
                self.lift_from = obj.lo[2]
                self._set("lift")
            return self._goto(eef, eef, CLOSE)
        if self.phase == "lift":
            target = np.array([*eef[:2], grasp_z + 0.15])
            if self.timer >= 8:  # judge the grasp once the hand has risen a few centimetres
                if obj.lo[2] < self.lift_from + 0.02:
                    if self.attempts >= self.max_attempts:
                        self._set("failed")
                    else:
                        self.attempts += 1
                        self._set("release")
                    return self._goto(eef, target, OPEN)
                self.grip_offset = eef[2] - obj.lo[2]
                self._set("carry")
            return self._goto(eef, target, CLOSE)
        if self.phase == "release":  # a failed grasp: open, rise, try again from above
            if self.timer >= 8:
                self._set("hover")
            return self._goto(eef, np.array([*eef[:2], eef[2] + 0.05]), OPEN)
        basket = object_extent(self.env, self.basket)
        over = np.array([*basket.centre[:2], basket.hi[2] + CARRY + self.grip_offset])
        if self.phase == "carry":
            # rise first, then travel: the object clears the others on the table
            if eef[2] < over[2] - 0.03 and np.linalg.norm(over[:2] - eef[:2]) > 0.05:
                return self._goto(eef, np.array([*eef[:2], over[2]]), CLOSE)
            if np.linalg.norm(over - eef) < TOLERANCE * 2 or self.timer > 80:
                self._set("lower")
            return self._goto(eef, over, CLOSE)
        if self.phase == "lower":
            target = np.array([*basket.centre[:2], basket.hi[2] + 0.03 + self.grip_offset])
            if np.linalg.norm(target - eef) < TOLERANCE or self.timer > 30:
                self._set("open")
            return self._goto(eef, target, CLOSE)
        if self.phase == "open":
            if self.timer >= RELEASE_STEPS:
                self._set("retreat")
            return self._goto(eef, eef, OPEN)
        # retreat (or failed): up and away, gripper open, until the episode ends
        return self._goto(eef, np.array([*eef[:2], basket.hi[2] + 0.25]), OPEN)

    def take_over(self, obs: dict, rest_bottom: float) -> str:
        """Go on from a scene another controller left: carry the object to the basket where it hangs in the hand
        (its bottom 2 cm above where it rested, under the hand), else open, rise and pick it from above.
        `rest_bottom`: the object's bottom at the episode's start."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=float)
        obj = object_extent(self.env, self.obj)
        held = obj.lo[2] > rest_bottom + 0.02 and np.linalg.norm(obj.centre[:2] - eef[:2]) < HELD_RADIUS
        if held:
            self.grip_offset = eef[2] - obj.lo[2]
        self.history.append("takeover")
        self._set("carry" if held else "release")
        return self.phase


@dataclass
class EpisodeResult:
    task_id: int
    episode: int
    success: bool
    steps: int
    attempts: int
    phases: list[str]
    seconds: float
    lead_steps: int = 0  # steps another controller (a served policy) drove before the expert took over
    lead_success: bool = False  # that controller finished the task itself: the expert had nothing to do


def reset_episode(env, task: le.LiberoTask, episode: int) -> dict:
    """The benchmark's initial state `episode` (0-49), or for `episode` >= 50 a placement the scene's own
    initializer samples (from the global NumPy generator, which the caller seeds), never a benchmark state;
    then openpi's wait steps; the first observation."""
    obs = env.reset()
    if episode < len(task.init_states):
        obs = env.set_init_state(task.init_states[episode])
    for _ in range(le.NUM_WAIT_STEPS):
        obs, _, _, _ = env.step(le.WAIT_ACTION)
    return obs


def run_episode(env, task: le.LiberoTask, episode: int, max_steps: int | None = None,
                on_step=None, execute=None, lead=None) -> EpisodeResult:
    """One expert episode from the benchmark's initial state `episode`. `on_step(obs, action)` sees each
    observation (after the wait steps) with the expert's action from it; `execute(action, phase)`, when given,
    is the action the environment gets instead (a perturbed one; `phase` the expert's). `lead(env, obs) ->
    (obs, steps, done)`, when given, drives the scene first (a served policy) and the expert takes over where it
    stops, with MAX_STEPS of its own; where the lead finishes the task, the expert does nothing and the result
    says so."""
    t0 = time.perf_counter()
    max_steps = max_steps or le.MAX_STEPS[task.suite]
    obs = reset_episode(env, task, episode)
    expert = PickPlaceExpert(env)
    lead_steps = 0
    if lead is not None:
        rest_bottom = object_extent(env, expert.obj).lo[2]
        obs, lead_steps, lead_done = lead(env, obs)
        if lead_done:
            return EpisodeResult(task.task_id, episode, False, 0, 0, [], time.perf_counter() - t0, lead_steps, True)
        expert.take_over(obs, rest_bottom)
    done, steps = False, 0
    while steps < max_steps and not done and expert.phase != "failed":
        action = expert.act(obs)
        if on_step is not None:
            on_step(obs, action)
        obs, _, done, _ = env.step((execute(action, expert.phase) if execute else action).tolist())
        steps += 1
    return EpisodeResult(task.task_id, episode, bool(done), steps, expert.attempts, expert.history,
                         time.perf_counter() - t0, lead_steps)


def measure(task_ids: list[int], episodes: int, first_episode: int = 0, log: Path | None = None,
            max_steps: int | None = None) -> dict[int, list[EpisodeResult]]:
    """The expert's success per task; each episode appended to `log` (jsonl) as it finishes, and episodes
    already there are not run again."""
    from tqdm import tqdm

    le.seed_globally()
    tasks = le.load_suite("object")
    done: dict[tuple[int, int], EpisodeResult] = {}
    if log is not None and log.is_file():
        for line in log.read_text().splitlines():
            r = EpisodeResult(**json.loads(line))
            done[(r.task_id, r.episode)] = r
    results: dict[int, list[EpisodeResult]] = {}
    bar = tqdm(total=len(task_ids) * episodes, desc="expert episodes", unit="ep")
    for t in task_ids:
        todo = [e for e in range(first_episode, first_episode + episodes) if (t, e) not in done]
        env = le.make_env(tasks[t]) if todo else None
        for e in range(first_episode, first_episode + episodes):
            if (t, e) not in done:
                r = run_episode(env, tasks[t], e, max_steps)
                done[(t, e)] = r
                if log is not None:
                    with log.open("a") as f:
                        f.write(json.dumps(vars(r)) + "\n")
            results.setdefault(t, []).append(done[(t, e)])
            bar.update(1)
            bar.set_postfix(task=t, ok=sum(x.success for x in results[t]), of=len(results[t]))
        if env is not None:
            env.close()
    bar.close()
    return results


def report(results: dict[int, list[EpisodeResult]]) -> str:
    from cofact_client.paired_stats import wilson

    tasks = le.load_suite("object")
    lines = [f"{'task':<5}{'instruction':<58}{'success':>9}  95% Wilson   steps  retries"]
    total = n_all = 0
    for t, rs in sorted(results.items()):
        k, n = sum(r.success for r in rs), len(rs)
        lo, hi = wilson(k, n)
        total, n_all = total + k, n_all + n
        steps = np.mean([r.steps for r in rs if r.success]) if k else float("nan")
        lines.append(f"{t:<5}{tasks[t].instruction:<58}{k:>4}/{n:<4} [{lo:.2f}, {hi:.2f}]  {steps:5.0f}  "
                     f"{sum(r.attempts - 1 for r in rs)}")
    lo, hi = wilson(total, n_all)
    lines.append(f"{'all':<63}{total:>4}/{n_all:<4} [{lo:.2f}, {hi:.2f}]")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from cofact_sim.libero_cli import parse_tasks

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="0,1", help="LIBERO-object task ids: 0,3,5 or 0-4 or all")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (the benchmark's initial states)")
    p.add_argument("--first-episode", type=int, default=0, help="the first initial state")
    p.add_argument("--log", type=Path, default=None, help="append each episode here (jsonl); a rerun resumes")
    args = p.parse_args(argv)
    try:
        task_ids = parse_tasks(args.tasks, 10)
    except ValueError as exc:
        sys.exit(f"cofact-libero-expert: {exc}")
    print(report(measure(task_ids, args.episodes, args.first_episode, args.log)))


if __name__ == "__main__":
    main()
