"""A served policy leads an episode, and the scripted expert takes over where it leaves the scene: demonstrations
from the states the policy itself reaches (DAgger's data, as an intervention: the expert's continuation is recorded,
the policy's steps are not). The policy is driven as `cofact-client libero` drives it (plain pi0.5, 5 actions of each
chunk, each request's noise seed from its step); how many steps it leads is drawn per episode, seeded, from a range.

    cofact-serve --ckpt RUN/train/checkpoints/004000/pretrained_model --threads 1 --port 8781 --grpc-port -1 &
    cofact-make-libero-dataset --out runs/libero/object_takeover --tasks 0,1 --init-states 20-49 --seed 10 \\
        --takeover-port 8781 --takeover-after 30-200
"""

from __future__ import annotations

import numpy as np

from cofact_lab.libero_served import REPLAN_STEPS, chunk
from cofact_sim import libero_conventions as le
from cofact_sim.libero_environment import request_seed

CONNECT_TIMEOUT_S = 10.0  # the server is started before the recording, so a short wait tells a wrong port


def parse_after(text: str) -> tuple[int, int]:
    """"30-200" -> (30, 200): the range the policy's number of steps is drawn from."""
    lo, _, hi = text.partition("-")
    try:
        first, last = int(lo), int(hi or lo)
    except ValueError:
        raise ValueError(f"--takeover-after {text!r}: a range of steps like 30-200") from None
    if not 0 < first <= last:
        raise ValueError(f"--takeover-after {text!r}: steps from 1 up, the first no larger than the last")
    return first, last


def lead_steps(seed: int, after: tuple[int, int]) -> int:
    """The episode's number of policy steps, drawn from AFTER by its own seed."""
    return int(np.random.default_rng([seed, 0x7A4E]).integers(after[0], after[1] + 1))


def connect(host: str, port: int):
    """The served policy and the checkpoint it names; a one-line error where nothing serves there."""
    from cofact_client.errors import PolicyError
    from cofact_client.websocket_policy import WebsocketPolicy

    try:
        policy = WebsocketPolicy(host=host, port=port, connect_timeout_s=CONNECT_TIMEOUT_S)
        return policy, str(policy.get_server_metadata().get("checkpoint", "?"))
    except PolicyError as exc:
        raise ValueError(f"--takeover-port {port}: no cofact-serve answers at {host}:{port} ({exc})") from None


class PolicyLead:
    """`lead(env, obs) -> (obs, steps, done)` for run_episode: the policy's STEPS steps from the reset scene."""

    def __init__(self, policy, task: le.LiberoTask, episode: int, seed: int, steps: int):
        self.policy, self.task, self.episode, self.seed, self.steps = policy, task, episode, seed, steps

    def __call__(self, env, obs: dict):
        plan: list[np.ndarray] = []
        done, step = False, 0
        while step < self.steps and not done:
            if not plan:
                agent, wrist = le.camera_images(obs)
                plan = list(chunk(self.policy, self.task.instruction, agent, wrist, le.robot_state(obs),
                                  request_seed(self.seed, self.task.task_id, self.episode, step))[:REPLAN_STEPS])
            obs, _, done, _ = env.step(np.asarray(plan.pop(0)).tolist())
            step += 1
        return obs, step, bool(done)
