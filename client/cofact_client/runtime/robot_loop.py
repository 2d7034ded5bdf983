"""Pieces of a robot's fixed-rate loop that do not depend on the robot: the loop's report and the action
watchdog around a real-time chunk broker (an action from a chunk observed too long ago is not executed)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cofact_client.runtime.realtime import RealTimeChunkBroker
from cofact_client.runtime.subscriber import Subscriber


@dataclass
class LoopReport:
    steps: int = 0
    commands_sent: int = 0
    chunks: int = 0
    missed_deadlines: int = 0
    waiting_for_first_chunk: int = 0  # ticks held before the first chunk arrived (start-up, not staleness)
    held_for_stale_actions: int = 0  # ticks held later: the plan ran out or grew too old
    held_for_stale_feedback: int = 0
    policy_commands: int = 0  # ticks that executed a policy action (through the safety layer)
    limited_commands: int = 0  # of those, the ones the safety layer clamped, rate-limited or rejected
    policy_errors: int = 0
    stopped_by: str = "max_steps"
    rtc: bool = False
    latency_ms_mean: float | None = None  # round trip of the requests, observation to reply
    delay_steps_mean: float | None = None  # steps between a chunk's observation and its take-over
    seams: int = 0  # chunk switches (the first chunk is none)
    seam_mean: float | None = None  # ||first joint target of the new chunk - last executed of the old||, rad
    seam_max: float | None = None
    step_mean: float | None = None  # the same jump between consecutive targets of one chunk, for scale
    jerk_mean: float | None = None  # mean ||third difference|| of the executed joint targets, rad/step^3


class ActionWatchdog:
    """An agent around the broker: an action from a chunk observed more than `deadline_s` ago is not executed
    (the chunk is dropped, the arm holds); the report counts why each tick held."""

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
