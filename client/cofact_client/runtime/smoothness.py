"""How smooth the executed actions were: the seams between chunks and the jerk, per episode.

A SmoothnessMeter listens to the episode loop and asks the chunk broker how many chunks have taken
over so far; an executed action whose chunk is not the previous executed action's starts a seam.

- seam discontinuity: at each chunk switch, ||a_first_of_new_chunk - a_last_executed_of_old_chunk||_2
  (over the measured action dims); `seam_mean` and `seam_max` over the episode's seams, `seams` their
  count. An episode's first chunk is no seam. `step_mean` is the same jump between consecutive actions
  of one chunk, for scale.
- mean jerk: the mean over steps t of ||Δ^k a_t||_2, Δ^k the k-th backward difference of the executed
  actions (a_t - a_{t-1} for k = 1), over windows of k + 1 consecutive executed steps (a held step,
  action None, breaks the run). Which k is jerk depends on what an action is: velocities (the reach
  world's gripper move per step, LIBERO's end-effector deltas) give k = 2; positions (the PiPer's joint
  targets) k = 3. In units of the action per step^k, not per second.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cofact_client.runtime.subscriber import Subscriber


def smoothness(actions: Sequence[np.ndarray | None], chunk_ids: Sequence[int], order: int = 2,
               dims: int | None = None) -> dict[str, Any]:
    """The figures for one episode: `actions[t]` executed at step t (None: held), `chunk_ids[t]` the chunk it
    came from (any label that changes at a switch). NaN-free: figures with nothing to average are None."""
    if order < 1:
        raise ValueError("order must be >= 1")
    seams, steps, jerks = [], [], []
    prev: np.ndarray | None = None
    prev_chunk = None
    run: list[np.ndarray] = []  # the current run of consecutive executed actions
    for action, chunk in zip(actions, chunk_ids, strict=True):
        if action is None:
            run = []
            continue
        a = np.asarray(action, np.float64).reshape(-1)
        a = a[:dims] if dims else a
        if prev is not None:
            jump = float(np.linalg.norm(a - prev))
            (seams if chunk != prev_chunk else steps).append(jump)
        run.append(a)
        if len(run) > order:
            run = run[-(order + 1):]
            jerks.append(float(np.linalg.norm(np.diff(np.stack(run), n=order, axis=0)[0])))
        prev, prev_chunk = a, chunk

    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    return {"seams": len(seams), "seam_mean": mean(seams), "seam_max": max(seams) if seams else None,
            "step_mean": mean(steps), "jerk_mean": mean(jerks), "jerk_order": order}


class SmoothnessMeter(Subscriber):
    """Collects one episode's executed actions and their chunks; `figures()` (also after an episode that
    raised) answers smoothness() of what ran. `broker`: anything with a live `chunks` count (ChunkBroker,
    RealTimeChunkBroker)."""

    def __init__(self, broker, order: int = 2, dims: int | None = None):
        self.broker, self.order, self.dims = broker, order, dims
        self.on_episode_start()

    def on_episode_start(self) -> None:
        self.actions: list[np.ndarray | None] = []
        self.chunk_ids: list[int] = []

    def on_step(self, step: int, observation, action) -> None:
        self.actions.append(None if action is None else np.array(action, np.float64, copy=True))
        self.chunk_ids.append(int(self.broker.chunks))

    def figures(self) -> dict[str, Any]:
        return smoothness(self.actions, self.chunk_ids, self.order, self.dims)
