"""The PiPer as a runtime Environment: each tick observes both cameras and the arm, and executes one
action through the safety layer (or holds). Stale feedback (no new joint feedback within
`feedback_deadline_s`, or the SDK reports the CAN link down) makes the tick unobservable: nothing is
sent and the arm's own position controller holds the last target. After any hold the next command is
measured from where the arm is, so nothing jumps."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from cofact_client.image_tools import resize_with_pad
from cofact_client.runtime import Environment
from cofact_piper.arm import N_JOINTS, Arm, ArmState
from cofact_piper.cameras import Camera
from cofact_piper.safety import SafetyFilter


def observation(top: np.ndarray, wrist: np.ndarray, state: ArmState, cfg, prompt: str) -> dict:
    """Both images resized as the checkpoint expects; state = joints (rad) + gripper (m), zero-padded."""
    vec = np.concatenate([state.joints, [state.gripper]]).astype(np.float32)
    if cfg.state_dim < len(vec):
        raise ValueError(f"the checkpoint's state has {cfg.state_dim} dims; the PiPer's has {len(vec)}")
    vec = np.pad(vec, (0, cfg.state_dim - len(vec)))
    k = cfg.wire_keys
    return {k["top"]: resize_with_pad(top, cfg.image_size, cfg.image_size),
            k["wrist"]: resize_with_pad(wrist, cfg.image_size, cfg.image_size), k["state"]: vec,
            k.get("prompt", "prompt"): prompt}


class PiperEnvironment(Environment):
    action_dims = N_JOINTS  # joint targets per action (then the gripper)

    def __init__(self, arm: Arm, top: Camera, wrist: Camera, cfg, safety: SafetyFilter, report,
                 recorder: Callable[[dict], None] | None = None, clock: Callable[[], float] = None):
        """`cfg`: the control loop's LoopConfig; `report`: its LoopReport, counted here per tick."""
        self.arm, self.top, self.wrist, self.cfg, self.safety = arm, top, wrist, cfg, safety
        self.report, self.recorder, self.clock = report, recorder, clock
        self.period = 1.0 / cfg.hz
        self.holding = False
        self.tick = -1
        self._now, self._state = 0.0, None

    def feedback_fresh(self, state: ArmState, now: float) -> bool:
        return state.ok and state.stamp > 0 and now - state.stamp <= self.cfg.feedback_deadline_s

    def reset(self) -> None:
        self.holding, self.tick = False, -1

    def observation(self) -> dict[str, Any] | None:
        self.tick += 1
        self._now = self.clock()
        self._state = self.arm.state()
        if not self.feedback_fresh(self._state, self._now):
            self.report.held_for_stale_feedback += 1  # send nothing: the arm keeps its last target
            self.holding = True
            self.safety.reanchor()
            return None
        return observation(self.top.read(), self.wrist.read(), self._state, self.cfg, self.cfg.instruction)

    def send(self, joints: np.ndarray, gripper: float) -> None:
        if not self.cfg.dry_run:
            self.arm.command(joints, gripper)
            self.report.commands_sent += 1

    def hold(self) -> None:
        """Hold where the arm is (measured), then measure the next command from there."""
        if not self.cfg.dry_run:
            self.arm.hold()
        self.safety.reanchor()

    def apply_action(self, action: np.ndarray | None) -> None:
        if action is None:
            if not self.holding:
                self.hold()
                self.holding = True
            return
        if self.holding:
            self.safety.reanchor()
            self.holding = False
        state = self._state
        cmd = self.safety.joint_command(action[:N_JOINTS], float(action[N_JOINTS]), state.joints, state.gripper,
                                        self.period)
        self.report.policy_commands += 1
        self.report.limited_commands += cmd.limited
        self.send(cmd.joints, cmd.gripper)
        if self.recorder:
            self.recorder({"step": self.tick, "t": self._now, "joints": state.joints.tolist(),
                           "gripper": state.gripper, "action": np.asarray(action).tolist(),
                           "command": cmd.joints.tolist(), "command_gripper": cmd.gripper})
