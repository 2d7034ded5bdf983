"""Starting and stopping an arm safely, shared by `cofact-client piper` and the lerobot Robot plugin:
connect, wait for fresh feedback, refuse an arm that reports an error, enable; move slowly through the
safety layer's rate limits; and on every exit hold where the arm is (never de-power: it would fall)."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from cofact_piper.arm import Arm, ArmError, ArmState
from cofact_piper.safety import SafetyFilter


def feedback_fresh(state: ArmState, now: float, deadline_s: float) -> bool:
    return state.ok and state.stamp > 0 and now - state.stamp <= deadline_s


def bring_up(arm: Arm, name: str, enable_timeout_s: float, feedback_deadline_s: float = 0.25,
             enable: bool = True) -> ArmState:
    """Connect; wait for fresh feedback; refuse an error status; enable all joints (unless `enable` is False)."""
    arm.connect()
    deadline = time.monotonic() + enable_timeout_s
    while not feedback_fresh(arm.state(), time.monotonic(), feedback_deadline_s):
        if time.monotonic() > deadline:
            raise ArmError(f"no feedback from the arm on {name} within {enable_timeout_s:g} s")
        time.sleep(0.02)
    state = arm.state()
    if state.error_code:
        raise ArmError(f"the arm reports error status {state.error_code:#x}; clear it before starting")
    if enable:
        arm.enable(enable_timeout_s)
    return state


def move_slowly(arm: Arm, safety: SafetyFilter, joints: np.ndarray, gripper: float, hz: float,
                send: Callable[[np.ndarray, float], None], feedback_deadline_s: float = 0.25,
                stopped: Callable[[], bool] = lambda: False, timeout_s: float = 30.0, tolerance: float = 0.01,
                clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                once: bool = False) -> None:
    """Go to a pose through the same rate limits as the policy's commands (`once`: send one step only)."""
    period = 1.0 / hz
    deadline = clock() + timeout_s
    safety.reanchor()
    while clock() < deadline and not stopped():
        state = arm.state()
        if not feedback_fresh(state, clock(), feedback_deadline_s):
            raise ArmError("arm feedback went stale while moving to the home pose")
        if np.max(np.abs(state.joints - joints)) < tolerance and abs(state.gripper - gripper) < 0.002:
            return
        cmd = safety.joint_command(joints, gripper, state.joints, state.gripper, period)
        send(cmd.joints, cmd.gripper)
        if once:
            return
        sleep(period)
    if not stopped():
        raise ArmError(f"did not reach the home pose within {timeout_s:g} s")


def hold_on_exit(arm: Arm) -> bool:
    """Stop by holding the measured position, never by cutting power. False when there was no feedback to
    hold at (the arm's own controller then keeps its last target)."""
    try:
        arm.hold()
    except ArmError:
        return False
    return True
