"""One LIBERO episode as a runtime Environment, with openpi's conventions (libero_env.py): reset sets
the benchmark's initial state, applies the scene perturbation and lets objects settle for the wait
steps; each observation is the two cameras (perturbed) and the 8-dim state under the server's wire
keys; the episode is done, and a success, when the task's goal holds."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cofact_client.runtime import Environment
from cofact_sim import libero_env as le
from cofact_sim.perturbations import PerturbationSpec, apply_to_image, apply_to_prompt, apply_to_scene, episode_rng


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


class LiberoEnvironment(Environment):
    smoothness_dims = 7  # the end-effector delta (6) and the gripper: LIBERO's action, velocity-like
    jerk_order = 2

    def __init__(self, env, task: le.LiberoTask, episode: int, spec: PerturbationSpec | None, seed: int,
                 image_keys: tuple[str, ...], state_key: str, prompt_key: str, keep_frames: bool = False):
        """`image_keys`: the agent view's wire key, then the wrist camera's (if the server takes one)."""
        self.env, self.task, self.episode, self.spec = env, task, episode, spec
        self.image_keys, self.state_key, self.prompt_key = image_keys, state_key, prompt_key
        # one generator per episode, drawn in a fixed order: the prompt, the scene, then the images step by step
        self.rng = episode_rng(seed, task.task_id, episode, spec) if spec else None
        self.prompt = apply_to_prompt(task.instruction, spec, self.rng) if spec else task.instruction
        self.frames: list[tuple[np.ndarray, np.ndarray]] | None = [] if keep_frames else None
        self.render: _Timed | None = None
        self._obs: dict | None = None
        self._done = False

    def reset(self) -> None:
        self.env.reset()
        self._obs = self.env.set_init_state(self.task.init_states[self.episode % len(self.task.init_states)])
        if self.spec:
            apply_to_scene(self.env, self.spec, self.rng)
        self.render = _Timed(self.env.env.sim.render)
        self.env.env.sim.render = self.render
        for _ in range(le.NUM_WAIT_STEPS):  # let objects settle, as openpi does
            self._obs, _, _, _ = self.env.step(le.WAIT_ACTION)

    def observation(self) -> dict[str, Any]:
        agent, wrist = le.camera_images(self._obs)
        if self.spec:
            agent, wrist = apply_to_image(agent, self.spec, self.rng), apply_to_image(wrist, self.spec, self.rng)
        if self.frames is not None:
            self.frames.append((agent, wrist))
        obs = dict(zip(self.image_keys, (agent, wrist)))
        obs[self.state_key] = le.robot_state(self._obs)
        obs[self.prompt_key] = str(self.prompt)
        return obs

    def apply_action(self, action: np.ndarray | None) -> None:
        self._obs, _, self._done, _ = self.env.step(np.asarray(action).tolist())

    def done(self) -> bool:
        return bool(self._done)

    def success(self) -> bool:
        return bool(self._done)

    def record(self) -> dict[str, Any]:
        return {"render_s": self.render.seconds if self.render else 0.0}
