"""What the runtime drives: an environment (a simulator or a robot) it can reset, observe and act on."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np


class Environment(abc.ABC):
    """One episode at a time. The runtime calls reset() once, then per step observation(),
    apply_action() and done(); success() once the episode is over."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Start a new episode (a scene sampled, a robot homed, objects settled)."""

    @abc.abstractmethod
    def observation(self) -> dict[str, Any] | None:
        """The request-ready observation of this step, keyed as the server's metadata says. None: nothing can
        be observed this step (a robot's stale feedback); the runtime then asks for no action and the
        environment keeps itself safe."""

    @abc.abstractmethod
    def apply_action(self, action: np.ndarray | None) -> None:
        """Execute one action. None: no action is ready (a real-time broker still waiting for a chunk), hold."""

    def done(self) -> bool:
        """The episode is over before the step limit (a simulator's task succeeded)."""
        return False

    def success(self) -> bool:
        """Whether the episode achieved its task (asked once, after the last step)."""
        return False

    def record(self) -> dict[str, Any]:
        """Fields this environment adds to the episode's log record (asked once, after the last step)."""
        return {}
