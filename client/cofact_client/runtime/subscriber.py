"""Hooks on the episode loop (logging, video frames, reports); every method is optional."""

from __future__ import annotations

from typing import Any

import numpy as np

from cofact_client.runtime.episode import EpisodeResult


class Subscriber:
    def on_episode_start(self) -> None:
        """After the environment and the agent were reset."""

    def on_step(self, step: int, observation: dict[str, Any] | None, action: np.ndarray | None) -> None:
        """After the step's action was applied (observation None: an unobservable step; action None: a hold)."""

    def on_episode_end(self, result: EpisodeResult) -> None:
        """After the last step (not called when the episode raised)."""
