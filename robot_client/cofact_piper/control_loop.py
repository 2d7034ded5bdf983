"""The fixed-rate control loop: execute the current chunk, fetch the next one meanwhile, stay safe.

Chunk seam: when k actions (replan_steps) of the current chunk have been executed, the next chunk is
requested in the background from the observation of that moment, while the remaining actions keep
running. When it arrives the loop *switches*: the rest of the old chunk is dropped and the new chunk
starts at the action matching the time that has passed since its observation was taken (so a slow
reply does not replay the past). The safety layer's rate limit smooths the seam.

Watchdog: actions of a chunk whose observation is older than `action_deadline_s` are not executed
(server slow): the arm holds; a failed request (server gone) drops the plan at once. Stale feedback (no new joint feedback within `feedback_deadline_s`, or the SDK reports the
CAN link down) stops all commands: the arm's own position controller holds the last target. Both
resume only when fresh again, re-anchored at the measured position, so nothing jumps.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cofact_client.image_tools import resize_with_pad
from cofact_piper.arm import Arm, ArmError, ArmState, N_JOINTS
from cofact_piper.cameras import Camera
from cofact_piper.safety import SafetyFilter

log = logging.getLogger(__name__)


@dataclass
class LoopConfig:
    instruction: str
    hz: float = 10.0
    replan_steps: int = 5
    max_steps: int = 300
    dry_run: bool = False
    action_deadline_s: float = 1.0
    feedback_deadline_s: float = 0.25
    image_size: int = 224
    state_dim: int = 7
    wire_keys: dict[str, str] = field(default_factory=lambda: {
        "top": "observation/image", "wrist": "observation/wrist_image", "state": "observation/state"})
    cofact: dict[str, Any] = field(default_factory=dict)


@dataclass
class LoopReport:
    steps: int = 0
    commands_sent: int = 0
    chunks: int = 0
    missed_deadlines: int = 0
    waiting_for_first_chunk: int = 0  # ticks held before the first chunk arrived (start-up, not staleness)
    held_for_stale_actions: int = 0  # ticks held later: the plan ran out or grew too old
    held_for_stale_feedback: int = 0
    limited_commands: int = 0
    policy_errors: int = 0
    stopped_by: str = "max_steps"


class ChunkFetcher:
    """One background request at a time; the result is picked up by the loop without waiting."""

    def __init__(self, policy, cofact: dict[str, Any]):
        self.policy, self.cofact = policy, cofact
        self._thread: threading.Thread | None = None
        self._result: tuple[float, np.ndarray] | None = None
        self.error: Exception | None = None
        self._lock = threading.Lock()

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def request(self, obs: dict[str, Any], obs_time: float) -> None:
        def run() -> None:
            try:
                actions = np.asarray(self.policy.infer(obs, **self.cofact)["actions"], dtype=np.float64)
                with self._lock:
                    self._result = (obs_time, actions)
            except Exception as exc:  # noqa: BLE001  (reported by the loop; it holds meanwhile)
                self.error = exc

        self.error = None
        self._thread = threading.Thread(target=run, daemon=True, name="chunk-fetch")
        self._thread.start()

    def take(self) -> tuple[float, np.ndarray] | None:
        with self._lock:
            result, self._result = self._result, None
        return result


def observation(top: np.ndarray, wrist: np.ndarray, state: ArmState, cfg: LoopConfig, prompt: str) -> dict:
    """Both images resized as the checkpoint expects; state = joints (rad) + gripper (m), zero-padded."""
    vec = np.concatenate([state.joints, [state.gripper]]).astype(np.float32)
    if cfg.state_dim < len(vec):
        raise ValueError(f"the checkpoint's state has {cfg.state_dim} dims; the PiPer's has {len(vec)}")
    vec = np.pad(vec, (0, cfg.state_dim - len(vec)))
    k = cfg.wire_keys
    return {k["top"]: resize_with_pad(top, cfg.image_size, cfg.image_size),
            k["wrist"]: resize_with_pad(wrist, cfg.image_size, cfg.image_size), k["state"]: vec, "prompt": prompt}


class ControlLoop:
    def __init__(self, arm: Arm, top: Camera, wrist: Camera, policy, cfg: LoopConfig,
                 safety: SafetyFilter | None = None, recorder: Callable[[dict], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.arm, self.top, self.wrist, self.policy, self.cfg = arm, top, wrist, policy, cfg
        self.safety = safety or SafetyFilter()
        self.recorder = recorder
        self.clock, self.sleep = clock, sleep
        self.stop_requested = threading.Event()
        self.report = LoopReport()

    def feedback_fresh(self, state: ArmState, now: float) -> bool:
        return state.ok and state.stamp > 0 and now - state.stamp <= self.cfg.feedback_deadline_s

    def _send(self, joints: np.ndarray, gripper: float) -> None:
        if not self.cfg.dry_run:
            self.arm.command(joints, gripper)
            self.report.commands_sent += 1

    def _hold(self) -> None:
        """Hold where the arm is (measured), then measure the next command from there."""
        if not self.cfg.dry_run:
            self.arm.hold()
        self.safety.reanchor()

    def move_to(self, joints: np.ndarray, gripper: float, timeout_s: float = 30.0, tolerance: float = 0.01) -> None:
        """Go to a pose slowly, through the same rate limits as the policy's commands."""
        period = 1.0 / self.cfg.hz
        deadline = self.clock() + timeout_s
        self.safety.reanchor()
        while self.clock() < deadline and not self.stop_requested.is_set():
            state = self.arm.state()
            if not self.feedback_fresh(state, self.clock()):
                raise ArmError("arm feedback went stale while moving to the home pose")
            if np.max(np.abs(state.joints - joints)) < tolerance and abs(state.gripper - gripper) < 0.002:
                return
            cmd = self.safety.joint_command(joints, gripper, state.joints, state.gripper, period)
            self._send(cmd.joints, cmd.gripper)
            if self.cfg.dry_run:
                return  # nothing moves in a dry run
            self.sleep(period)
        if not self.stop_requested.is_set():
            raise ArmError(f"did not reach the home pose within {timeout_s:g} s")

    def run(self) -> LoopReport:
        cfg, rep = self.cfg, self.report
        period = 1.0 / cfg.hz
        fetcher = ChunkFetcher(self.policy, cfg.cofact)
        plan: deque[np.ndarray] = deque()
        plan_time = 0.0  # when the observation behind the current plan was taken
        executed_in_chunk = 0
        holding = False
        next_tick = self.clock()
        for step in range(cfg.max_steps):
            if self.stop_requested.is_set():
                rep.stopped_by = "signal"
                break
            now = self.clock()
            state = self.arm.state()
            if not self.feedback_fresh(state, now):
                rep.held_for_stale_feedback += 1  # send nothing: the arm keeps its last target
                holding = True
                self.safety.reanchor()
            else:
                if fetcher.error is not None:  # server gone or failing: stop following the old plan now
                    rep.policy_errors += 1
                    log.warning("policy request failed: %s", fetcher.error)
                    fetcher.error = None
                    plan.clear()
                arrived = fetcher.take()
                if arrived is not None:  # switch at the seam, skipping what is already in the past
                    obs_time, chunk = arrived
                    skip = int((now - obs_time) / period)
                    plan = deque(chunk[skip:])
                    plan_time, executed_in_chunk = obs_time, 0
                    rep.chunks += 1
                need_new = not plan or executed_in_chunk >= cfg.replan_steps
                if need_new and not fetcher.busy:
                    obs = observation(self.top.read(), self.wrist.read(), state, cfg, cfg.instruction)
                    fetcher.request(obs, now)
                if plan and now - plan_time <= cfg.action_deadline_s:
                    action = plan.popleft()
                    executed_in_chunk += 1
                    if holding:
                        self.safety.reanchor()
                        holding = False
                    cmd = self.safety.joint_command(action[:N_JOINTS], float(action[N_JOINTS]), state.joints,
                                                    state.gripper, period)
                    rep.limited_commands += cmd.limited
                    self._send(cmd.joints, cmd.gripper)
                    if self.recorder:
                        self.recorder({"step": step, "t": now, "joints": state.joints.tolist(),
                                       "gripper": state.gripper, "action": np.asarray(action).tolist(),
                                       "command": cmd.joints.tolist(), "command_gripper": cmd.gripper})
                else:
                    if not holding:
                        self._hold()
                        holding = True
                    if plan:  # the plan is too old to execute: drop it
                        plan.clear()
                    if rep.chunks:
                        rep.held_for_stale_actions += 1
                    else:
                        rep.waiting_for_first_chunk += 1
            rep.steps = step + 1
            next_tick += period
            delay = next_tick - self.clock()
            if delay > 0:
                self.sleep(delay)
            else:
                rep.missed_deadlines += 1
                next_tick = self.clock()  # do not try to catch up: that would burst commands
        return rep
