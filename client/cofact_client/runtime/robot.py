"""What a robot supplies to the robot loop (robot_loop.py): a RobotEnvironment that reads and commands it, and a
SafetyFilter between the policy and it. Both are protocols: the PiPer (cofact_piper) and any lerobot Robot
(cofact_robot) implement them; nothing here knows a robot's names or units.

An action is a vector in the robot's own units; its first `action_dims` entries are what the robot executes.
A reading's `position` is the measured value of each of those entries (what a step is measured from after a
hold, and what a hold keeps)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class RobotError(RuntimeError):
    """The robot cannot be used as asked (no feedback, a pose not reached, an error status)."""


@dataclass(frozen=True)
class RobotReading:
    state: np.ndarray  # the proprioceptive vector a request sends (before padding to the checkpoint's state)
    position: np.ndarray  # [action_dims]: the measured value of each commanded entry
    stamp: float  # the loop's clock when the newest feedback arrived (0 before any)
    ok: bool = True  # the link to the robot is alive


class RobotEnvironment(Protocol):
    """One robot as the loop reads and commands it. Starting it (connect, enable, home) and stopping it are its
    command line's; the loop only reads, commands and holds."""

    action_dims: int  # the leading entries of a policy action this robot executes
    motion_dims: int  # of those, the leading ones the smoothness figures measure (joint targets, say)
    cameras: tuple[str, ...]  # its camera names, in the order a request sends them

    def read(self) -> RobotReading: ...

    def images(self) -> dict[str, np.ndarray]:
        """Camera name -> HxWx3 uint8 at the last read (asked only when that read is fresh)."""

    def command(self, target: np.ndarray) -> None:
        """Send one target [action_dims], already through the safety filter."""

    def hold(self) -> None:
        """Keep where it is now (measured). Never de-powers: an arm would fall."""


@dataclass(frozen=True)
class SafeTarget:
    target: np.ndarray  # what may be sent
    limited: bool  # the asked target was clamped, rate-limited or rejected


class SafetyFilter(Protocol):
    """Every command goes through it. `measured` anchors the first step after reanchor()."""

    def reanchor(self) -> None:
        """Forget the previous command: the next is measured from the robot's position (after a hold)."""

    def limit(self, target: np.ndarray, measured: np.ndarray, dt: float) -> SafeTarget: ...


class Feedback(Protocol):
    stamp: float
    ok: bool


def feedback_fresh(feedback: Feedback, now: float, deadline_s: float) -> bool:
    """The robot's feedback is recent enough to act on: the link is up, some arrived, none older than deadline_s."""
    return feedback.ok and feedback.stamp > 0 and now - feedback.stamp <= deadline_s


def move_slowly(robot: RobotEnvironment, safety: SafetyFilter, target: np.ndarray, hz: float,
                send: Callable[[np.ndarray], None] | None = None, feedback_deadline_s: float = 0.25,
                stopped: Callable[[], bool] = lambda: False, timeout_s: float = 30.0,
                tolerance: float | np.ndarray = 0.01, clock: Callable[[], float] = time.monotonic,
                sleep: Callable[[float], None] = time.sleep, once: bool = False) -> None:
    """Go to a pose through the same limits as the policy's commands (`once`: one step only; `send`: instead of
    robot.command). Raises RobotError when feedback goes stale or the pose is not reached within timeout_s."""
    send = send or robot.command
    target = np.asarray(target, dtype=np.float64)
    period = 1.0 / hz
    deadline = clock() + timeout_s
    safety.reanchor()
    while clock() < deadline and not stopped():
        reading = robot.read()
        if not feedback_fresh(reading, clock(), feedback_deadline_s):
            raise RobotError("feedback went stale while moving to the home pose")
        if (np.abs(reading.position - target) < tolerance).all():
            return
        send(safety.limit(target, reading.position, period).target)
        if once:
            return
        sleep(period)
    if not stopped():
        raise RobotError(f"did not reach the home pose within {timeout_s:g} s")
