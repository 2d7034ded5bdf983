"""What an episode ended with: produced by the loop, heard by its subscribers."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class EpisodeResult:
    steps: int  # loop steps taken (a robot's held or unobservable steps count too)
    done: bool  # the environment ended the episode
    success: bool
    stopped: bool  # a stop was requested
