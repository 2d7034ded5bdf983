"""Starting and stopping an arm safely, shared by `cofact-client piper` and the lerobot Robot plugin:
connect, wait for fresh feedback, refuse an arm that reports an error, enable; and on every exit hold where the
arm is (never de-power: it would fall). Moving it slowly is the robot loop's move_slowly (piper_robot.home)."""

from __future__ import annotations

import time

from cofact_client.runtime.robot import feedback_fresh
from cofact_piper.arm import Arm, ArmError, ArmState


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


def hold_on_exit(arm: Arm) -> bool:
    """Stop by holding the measured position, never by cutting power. False when there was no feedback to
    hold at (the arm's own controller then keeps its last target)."""
    try:
        arm.hold()
    except ArmError:
        return False
    return True
