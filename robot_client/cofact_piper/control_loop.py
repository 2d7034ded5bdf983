"""The fixed-rate control loop: the PiPer environment (piper_env.py) on the client runtime at `hz`,
with the real-time chunk broker and this robot's watchdog around it.

Chunk seam: when k actions (replan_steps) of the current chunk have been executed, the next chunk is
requested in the background from the observation of that moment, while the remaining actions keep
running. When it arrives the broker *switches*: the rest of the old chunk is dropped and the new chunk
starts at the action matching the time that has passed since its observation was taken (so a slow
reply does not replay the past). The safety layer's rate limit smooths the seam. With `rtc` each
request also carries the actions of the current chunk not yet executed and the delay estimated from the
last reply's round trip, and the server denoises the new chunk to continue them (real-time chunking),
so the seam is smooth before the rate limit sees it.

The report measures the seams (the jump in joint targets, rad, between the last executed action of a
chunk and the first of the next), the mean jerk of the joint targets (third difference, rad/step^3;
cofact_client.runtime.smoothness) and counts the commands the safety layer limited (clamped,
rate-limited or rejected).

Watchdog: actions of a chunk whose observation is older than `action_deadline_s` are not executed
(server slow): the arm holds; a failed request (server gone) drops the plan at once. Stale feedback
(piper_env.py) stops all commands. Both resume only when fresh again, re-anchored at the measured
position, so nothing jumps.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cofact_client.runtime import FixedRate, RealTimeChunkBroker, Runtime, SmoothnessMeter
from cofact_client.runtime.robot_loop import ActionWatchdog, LoopReport, StepCounter
from cofact_piper.arm import Arm, ArmState
from cofact_piper.bring_up import move_slowly
from cofact_piper.safety import SafetyFilter

__all__ = ["ActionWatchdog", "ControlLoop", "LoopConfig", "LoopReport", "piper_loop"]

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
    rtc: bool = False  # send real-time chunking inputs (leftover actions, the measured delay) with each request
    rtc_horizon: int | None = None  # guide only this many of the new chunk's actions (None: the whole overlap)


class ControlLoop:
    """The loop around one arm's environment: any Environment with `arm`, `safety`, `report` (a LoopReport it
    counts into), `send(joints, gripper)`, `feedback_fresh(state, now)` and `action_dims` (the joint targets
    in an action, which the smoothness figures measure). A second arm brings its own environment."""

    def __init__(self, environment, policy, cfg: LoopConfig, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.environment, self.policy, self.cfg = environment, policy, cfg
        self.arm: Arm = environment.arm
        self.safety: SafetyFilter = environment.safety
        self.report: LoopReport = environment.report
        self.clock, self.sleep = clock, sleep
        self.stop_requested = threading.Event()
        self.broker = RealTimeChunkBroker(policy, cfg.replan_steps, 1.0 / cfg.hz, clock=clock, cofact=cfg.cofact,
                                          send_rtc=cfg.rtc, rtc_horizon=cfg.rtc_horizon,
                                          on_error=lambda exc: log.warning("policy request failed: %s", exc))

    def feedback_fresh(self, state: ArmState, now: float) -> bool:
        return self.environment.feedback_fresh(state, now)

    def move_to(self, joints: np.ndarray, gripper: float, timeout_s: float = 30.0, tolerance: float = 0.01) -> None:
        """Go to a pose slowly, through the same rate limits as the policy's commands."""
        move_slowly(self.arm, self.safety, joints, gripper, self.cfg.hz, self.environment.send,
                    self.cfg.feedback_deadline_s, self.stop_requested.is_set, timeout_s, tolerance, self.clock,
                    self.sleep, once=self.cfg.dry_run)  # nothing moves in a dry run

    def run(self) -> LoopReport:
        rep = self.report
        pace = FixedRate(self.cfg.hz, self.clock, self.sleep)
        meter = SmoothnessMeter(self.broker, order=3, dims=self.environment.action_dims)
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


def piper_loop(arm: Arm, top, wrist, policy, cfg: LoopConfig, safety: SafetyFilter | None = None,
               recorder: Callable[[dict], None] | None = None, clock: Callable[[], float] = time.monotonic,
               sleep: Callable[[float], None] = time.sleep) -> ControlLoop:
    """The PiPer's loop: its environment (both cameras, the arm, the safety layer) on the control loop."""
    from cofact_piper.piper_env import PiperEnvironment

    environment = PiperEnvironment(arm, top, wrist, cfg, safety or SafetyFilter(), LoopReport(), recorder, clock)
    return ControlLoop(environment, policy, cfg, clock, sleep)
