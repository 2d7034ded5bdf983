"""A robot behind its safety filter as the runtime's Environment: each tick reads the robot and builds the request's
observation with the server's wire keys, and executes one action through the safety filter (or holds).

Stale feedback (none newer than `feedback_deadline_s`, the link down, or a position that is not finite) makes the
tick unobservable: nothing is sent and the robot's own controller keeps its last target. After any hold the next
command is measured from where the robot is, so nothing jumps."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cofact_client.image_tools import resize_with_pad
from cofact_client.metadata import ServerMetadata
from cofact_client.runtime.environment import Environment
from cofact_client.runtime.robot import RobotEnvironment, RobotReading, SafetyFilter, feedback_fresh


@dataclass(frozen=True)
class WireLayout:
    """How a reading becomes a request: which wire key each camera's image goes to, the state's key and length
    (zero-padded to the checkpoint's), the prompt's key and the image size. Taken from the server's metadata."""

    image_keys: dict[str, str]  # camera name -> wire key
    state_key: str
    prompt_key: str
    state_dim: int
    image_size: int

    @classmethod
    def from_metadata(cls, meta: ServerMetadata, cameras: Sequence[str]) -> WireLayout:
        """The robot's cameras, in order, to the server's image keys, in its order. ValueError when the counts
        differ."""
        if len(cameras) != len(meta.image_keys):
            raise ValueError(f"the server wants {len(meta.image_keys)} camera images ({', '.join(meta.image_keys)}); "
                             f"the robot has {len(cameras)} ({', '.join(cameras) or 'none'})")
        return cls(dict(zip(cameras, meta.image_keys, strict=True)), meta.state_key, meta.prompt_key,
                   meta.state_dim, int(meta.image_resolution[0]))


def observation(reading: RobotReading, images: dict[str, np.ndarray], wire: WireLayout, prompt: str) -> dict[str, Any]:
    """The request for one reading: each camera's image resized as the checkpoint expects, the state padded."""
    state = np.asarray(reading.state, dtype=np.float32)
    if wire.state_dim < len(state):
        raise ValueError(f"the checkpoint's state has {wire.state_dim} dims; the robot's has {len(state)}")
    obs: dict[str, Any] = {key: resize_with_pad(images[name], wire.image_size, wire.image_size)
                           for name, key in wire.image_keys.items()}
    obs[wire.state_key] = np.pad(state, (0, wire.state_dim - len(state)))
    obs[wire.prompt_key] = prompt
    return obs


class SafeRobot(Environment):
    def __init__(self, robot: RobotEnvironment, safety: SafetyFilter, cfg, report,
                 recorder: Callable[[dict], None] | None = None, clock: Callable[[], float] = time.monotonic):
        """`cfg`: the robot loop's LoopConfig; `report`: its LoopReport, counted here per tick; `recorder` gets
        one record per executed action (step, t, state, action, command)."""
        self.robot, self.safety, self.cfg, self.report = robot, safety, cfg, report
        self.recorder, self.clock = recorder, clock
        self.period = 1.0 / cfg.hz
        self.holding = False
        self.tick = -1
        self._now, self._reading = 0.0, None

    def reset(self) -> None:
        self.holding, self.tick = False, -1

    def observation(self) -> dict[str, Any] | None:
        self.tick += 1
        reading = self._reading = self.robot.read()
        self._now = self.clock()  # after the read: a read slower than the deadline is stale feedback
        if not (feedback_fresh(reading, self._now, self.cfg.feedback_deadline_s)
                and np.isfinite(reading.position).all()):
            self.report.held_for_stale_feedback += 1  # send nothing: the robot keeps its last target
            self.holding = True
            self.safety.reanchor()
            return None
        return observation(reading, self.robot.images(), self.cfg.wire, self.cfg.instruction)

    def send(self, target: np.ndarray) -> None:
        if not self.cfg.dry_run:
            self.robot.command(target)
            self.report.commands_sent += 1

    def hold(self) -> None:
        """Hold where the robot is (measured), then measure the next command from there."""
        if not self.cfg.dry_run:
            self.robot.hold()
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
        reading = self._reading
        safe = self.safety.limit(np.asarray(action)[:self.robot.action_dims], reading.position, self.period)
        self.report.policy_commands += 1
        self.report.limited_commands += safe.limited
        self.send(safe.target)
        if self.recorder:
            self.recorder({"step": self.tick, "t": self._now, "state": np.asarray(reading.state).tolist(),
                           "action": np.asarray(action).tolist(), "command": safe.target.tolist()})
