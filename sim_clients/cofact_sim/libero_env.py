"""LIBERO suites, tasks and environments, with openpi's evaluation conventions
(openpi examples/libero): render at 256, rotate 180 degrees, resize-with-pad to 224, an 8-dim
state, 10 wait steps, per-suite step limits, the env's own instruction as prompt."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cofact_client.image_tools import resize_with_pad, to_uint8
from cofact_sim.libero_setup import prepare_libero

SUITES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "10": "libero_10",
          "90": "libero_90"}
MAX_STEPS = {"spatial": 220, "object": 280, "goal": 300, "10": 520, "90": 400}
NUM_WAIT_STEPS = 10
WAIT_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]  # hold still, gripper open, while objects settle
RENDER_SIZE = 256
MODEL_IMAGE_SIZE = 224
DEFAULT_SEED = 7


@dataclass(frozen=True)
class LiberoTask:
    suite: str
    task_id: int
    name: str
    instruction: str
    bddl_file: Path
    init_states: np.ndarray  # the benchmark's fixed initial states, one per episode


def load_suite(suite: str) -> list[LiberoTask]:
    if suite not in SUITES:
        raise ValueError(f"unknown LIBERO suite {suite!r}; expected one of {sorted(SUITES)}")
    prepare_libero()
    from libero.libero import benchmark, get_libero_path

    bench = benchmark.get_benchmark_dict()[SUITES[suite]]()
    tasks = []
    for i in range(bench.n_tasks):
        t = bench.get_task(i)
        tasks.append(LiberoTask(suite, i, t.name, t.language,
                                Path(get_libero_path("bddl_files")) / t.problem_folder / t.bddl_file,
                                np.asarray(bench.get_task_init_states(i))))
    return tasks


def make_env(task: LiberoTask, seed: int = DEFAULT_SEED):
    prepare_libero()
    from libero.libero.envs import OffScreenRenderEnv

    env = OffScreenRenderEnv(bddl_file_name=str(task.bddl_file), camera_heights=RENDER_SIZE,
                             camera_widths=RENDER_SIZE)
    env.seed(seed)
    return env


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion -> axis-angle, as openpi's LIBERO example computes it."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = np.clip(quat[3], -1.0, 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(quat[3]) / den


def camera_images(obs: dict) -> tuple[np.ndarray, np.ndarray]:
    """Agent-view and wrist images as the policy sees them: rotated 180 degrees, padded to 224."""
    agent = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    wrist = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
    return (to_uint8(resize_with_pad(agent, MODEL_IMAGE_SIZE, MODEL_IMAGE_SIZE)),
            to_uint8(resize_with_pad(wrist, MODEL_IMAGE_SIZE, MODEL_IMAGE_SIZE)))


def robot_state(obs: dict) -> np.ndarray:
    """eef position (3) + eef orientation as axis-angle (3) + gripper joint positions (2)."""
    return np.concatenate([obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"]),
                           obs["robot0_gripper_qpos"]]).astype(np.float32)


def policy_observation(agent: np.ndarray, wrist: np.ndarray, state: np.ndarray, prompt: str) -> dict:
    return {"observation/image": agent, "observation/wrist_image": wrist, "observation/state": state,
            "prompt": str(prompt)}
