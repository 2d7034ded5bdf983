"""A safety filter for any robot (runtime/robot.py's SafetyFilter), in the action's own units: each entry is
clamped into [low, high] where the robot declares limits, moves at most max_speed * dt from the previous command
(or from the measured position after a hold or at start); a target with any entry not finite, or of another
length, is not followed (the command stays where the previous one, or the robot, was). Pure numpy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cofact_client.runtime.robot import SafeTarget


@dataclass(frozen=True)
class ActionLimits:
    low: np.ndarray  # [D], -inf where nothing is declared
    high: np.ndarray  # [D], +inf where nothing is declared
    max_speed: np.ndarray  # [D] units per second, +inf: no rate limit

    @classmethod
    def unbounded(cls, dims: int, max_speed: float | None = None) -> ActionLimits:
        return cls(np.full(dims, -np.inf), np.full(dims, np.inf),
                   np.full(dims, np.inf if max_speed is None else float(max_speed)))

    def __post_init__(self):
        shapes = {np.shape(self.low), np.shape(self.high), np.shape(self.max_speed)}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"action limits: low, high and max_speed must be vectors of one length, got {shapes}")
        if (np.asarray(self.low) > np.asarray(self.high)).any() or (np.asarray(self.max_speed) <= 0).any():
            raise ValueError("action limits: each low must be <= its high and each max_speed > 0")


class LimitFilter:
    def __init__(self, limits: ActionLimits):
        self.limits = limits
        self._last: np.ndarray | None = None

    def reanchor(self) -> None:
        self._last = None

    def limit(self, target: np.ndarray, measured: np.ndarray, dt: float) -> SafeTarget:
        """`measured` must be finite (the loop does not act on a reading that is not)."""
        lim = self.limits
        ref = self._last if self._last is not None else np.asarray(measured, dtype=np.float64)
        ref = np.clip(ref, lim.low, lim.high)
        asked = np.asarray(target, dtype=np.float64)
        limited = asked.shape != ref.shape or not np.isfinite(asked).all()
        if limited:
            asked = ref
        step = np.clip(np.clip(asked, lim.low, lim.high) - ref, -lim.max_speed * dt, lim.max_speed * dt)
        out = np.clip(ref + step, lim.low, lim.high)
        self._last = out
        return SafeTarget(out, limited or not np.allclose(out, asked))
