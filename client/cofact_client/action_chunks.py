"""Executing action chunks: run the first k actions of each chunk, then ask again (openpi's
replan-every-k convention)."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from cofact_client.policy import Policy


class ActionChunkExecutor:
    def __init__(self, policy: Policy, replan_steps: int = 5, **cofact: Any):
        if replan_steps < 1:
            raise ValueError("replan_steps must be >= 1")
        self.policy = policy
        self.replan_steps = replan_steps
        self.cofact = cofact
        self._queue: deque[np.ndarray] = deque()
        self.last_reply: dict[str, Any] | None = None

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        """The next action; queries the policy when the current chunk's k actions are used up."""
        if not self._queue:
            self.last_reply = self.policy.infer(obs, **self.cofact)
            chunk = np.asarray(self.last_reply["actions"])
            if chunk.ndim != 2 or len(chunk) == 0:
                raise ValueError(f"expected an action chunk [H, D], got shape {chunk.shape}")
            self._queue.extend(chunk[: self.replan_steps])
        return self._queue.popleft()

    def reset(self) -> None:
        self._queue.clear()
