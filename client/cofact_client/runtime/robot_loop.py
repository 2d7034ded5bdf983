"""The robot loop: any robot (a RobotEnvironment behind a SafetyFilter, runtime/robot.py) on the client runtime at
`hz`, with the real-time chunk broker, the action watchdog and the report around it. Nothing here knows a robot's
names or units: an action is a vector in the robot's own units.

Chunk seam: when k actions (replan_steps) of the current chunk have been executed, the next chunk is requested in
the background from the observation of that moment, while the remaining actions keep running. When it arrives the
broker *switches*: the rest of the old chunk is dropped and the new chunk starts at the action matching the time
that has passed since its observation was taken (so a slow reply does not replay the past). The safety filter's
rate limit smooths the seam. With `rtc` each request also carries the actions of the current chunk not yet executed
and the delay estimated from the last reply's round trip, and the server denoises the new chunk to continue them
(real-time chunking), so the seam is smooth before the rate limit sees it.

The report measures the seams (the jump in the robot's motion targets between the last executed action of a chunk
and the first of the next), the mean jerk of those targets (third difference per step^3;
cofact_client.runtime.smoothness), both in the action's units, and counts the commands the safety filter limited
(clamped, rate-limited or rejected).

Watchdog: actions of a chunk whose observation is older than `action_deadline_s` are not executed (server slow):
the robot holds; a failed request (server gone) drops the plan at once. Stale feedback (safe_robot.py) stops all
commands. Both resume only when fresh again, re-anchored at the measured position, so nothing jumps.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cofact_client.runtime.loop import FixedRate, Runtime
from cofact_client.runtime.realtime import RealTimeChunkBroker
from cofact_client.runtime.robot import RobotEnvironment, SafetyFilter, move_slowly
from cofact_client.runtime.safe_robot import SafeRobot, WireLayout
from cofact_client.runtime.smoothness import SmoothnessMeter
from cofact_client.runtime.subscriber import Subscriber

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    instruction: str
    wire: WireLayout  # the server's keys and sizes (WireLayout.from_metadata)
    hz: float = 10.0
    replan_steps: int = 5
    max_steps: int = 300
    dry_run: bool = False  # run everything, send no motion command
    action_deadline_s: float = 1.0
    feedback_deadline_s: float = 0.25
    cofact: dict[str, Any] = field(default_factory=dict)
    rtc: bool = False  # send real-time chunking inputs (leftover actions, the measured delay) with each request
    rtc_horizon: int | None = None  # guide only this many of the new chunk's actions (None: the whole overlap)


@dataclass
class LoopReport:
    steps: int = 0
    commands_sent: int = 0
    chunks: int = 0
    missed_deadlines: int = 0
    waiting_for_first_chunk: int = 0  # ticks held before the first chunk arrived (start-up, not staleness)
    held_for_stale_actions: int = 0  # ticks held later: the plan ran out or grew too old
    held_for_stale_feedback: int = 0
    policy_commands: int = 0  # ticks that executed a policy action (through the safety filter)
    limited_commands: int = 0  # of those, the ones the safety filter clamped, rate-limited or rejected
    policy_errors: int = 0
    stopped_by: str = "max_steps"
    rtc: bool = False
    latency_ms_mean: float | None = None  # round trip of the requests, observation to reply
    delay_steps_mean: float | None = None  # steps between a chunk's observation and its take-over
    seams: int = 0  # chunk switches (the first chunk is none)
    seam_mean: float | None = None  # ||first motion target of the new chunk - last executed of the old||
    seam_max: float | None = None
    step_mean: float | None = None  # the same jump between consecutive targets of one chunk, for scale
    jerk_mean: float | None = None  # mean ||third difference|| of the executed motion targets, per step^3


class ActionWatchdog:
    """An agent around the broker: an action from a chunk observed more than `deadline_s` ago is not executed
    (the chunk is dropped, the robot holds); the report counts why each tick held."""

    def __init__(self, broker: RealTimeChunkBroker, deadline_s: float, report: LoopReport):
        self.broker, self.deadline_s, self.report = broker, deadline_s, report

    def reset(self) -> None:
        self.broker.reset()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        action = self.broker.infer(obs)["actions"]
        chunk = self.broker.chunk
        if action is not None and self.broker.clock() - chunk.observed_at > self.deadline_s:
            self.broker.drop_chunk()  # too old to execute
            action = None
        rep = self.report
        rep.chunks, rep.policy_errors = self.broker.chunks, self.broker.errors
        if action is None:
            if rep.chunks:
                rep.held_for_stale_actions += 1
            else:
                rep.waiting_for_first_chunk += 1
        return {"actions": action}


class StepCounter(Subscriber):
    """Keeps the report's step count live (a caller may read it while the loop runs)."""

    def __init__(self, report: LoopReport):
        self.report = report

    def on_step(self, step: int, observation, action) -> None:
        self.report.steps = step + 1


class RobotLoop:
    """One robot's episodes on the runtime. `stop_requested` ends the episode at the next tick (the robot holds);
    `report` is live while it runs."""

    def __init__(self, robot: RobotEnvironment, safety: SafetyFilter, policy, cfg: LoopConfig,
                 recorder: Callable[[dict], None] | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.robot, self.safety, self.policy, self.cfg = robot, safety, policy, cfg
        self.clock, self.sleep = clock, sleep
        self.report = LoopReport()
        self.environment = SafeRobot(robot, safety, cfg, self.report, recorder, clock)
        self.stop_requested = threading.Event()
        self.broker = RealTimeChunkBroker(policy, cfg.replan_steps, 1.0 / cfg.hz, clock=clock, cofact=cfg.cofact,
                                          send_rtc=cfg.rtc, rtc_horizon=cfg.rtc_horizon,
                                          on_error=lambda exc: log.warning("policy request failed: %s", exc))

    def move_to(self, target: np.ndarray, timeout_s: float = 30.0, tolerance: float | np.ndarray = 0.01) -> None:
        """Go to a pose slowly, through the same safety filter as the policy's commands (one step in a dry run)."""
        move_slowly(self.robot, self.safety, target, self.cfg.hz, self.environment.send, self.cfg.feedback_deadline_s,
                    self.stop_requested.is_set, timeout_s, tolerance, self.clock, self.sleep, once=self.cfg.dry_run)

    def run(self) -> LoopReport:
        rep = self.report
        pace = FixedRate(self.cfg.hz, self.clock, self.sleep)
        meter = SmoothnessMeter(self.broker, order=3, dims=self.robot.motion_dims)
        runtime = Runtime(self.environment, ActionWatchdog(self.broker, self.cfg.action_deadline_s, rep),
                          self.cfg.max_steps, [StepCounter(rep), meter], pace, self.stop_requested)
        try:
            result = runtime.run_episode()
        finally:
            rep.missed_deadlines = pace.missed
            self._measured(meter)
        rep.stopped_by = "signal" if result.stopped else "max_steps"
        return rep

    def _measured(self, meter: SmoothnessMeter) -> None:
        rep, broker = self.report, self.broker
        rep.rtc = self.cfg.rtc
        figures = meter.figures()
        for name in ("seams", "seam_mean", "seam_max", "step_mean", "jerk_mean"):
            setattr(rep, name, figures[name])
        if broker.latencies_s:
            rep.latency_ms_mean = 1e3 * sum(broker.latencies_s) / len(broker.latencies_s)
        if broker.delays:
            rep.delay_steps_mean = sum(broker.delays) / len(broker.delays)
