"""The one episode loop every client runs: observe, ask the agent for an action, apply it, until the
environment is done, the step limit is reached or a stop is requested. A robot paces it (FixedRate);
a simulator runs it as fast as the policy answers."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from cofact_client.runtime.environment import Environment
from cofact_client.runtime.episode import EpisodeResult
from cofact_client.runtime.subscriber import Subscriber


class Agent(Protocol):
    """A policy that answers one action per step: the chunk broker, or a wrapper around it."""

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """{"actions": one action [D], or None when none is ready (hold)}."""

    def reset(self) -> None: ...


class FixedRate:
    """Paces a loop at `hz`: sleeps out what is left of each period; a late step is counted, not caught up
    (catching up would burst commands)."""

    def __init__(self, hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        self.period, self.clock, self.sleep = 1.0 / hz, clock, sleep
        self.missed = 0
        self._next: float | None = None

    def start(self) -> None:
        self._next = self.clock()

    def wait(self) -> None:
        if self._next is None:
            self.start()
        self._next += self.period
        delay = self._next - self.clock()
        if delay > 0:
            self.sleep(delay)
        else:
            self.missed += 1
            self._next = self.clock()


class Runtime:
    """Runs episodes of one environment with one agent. `steps` is live, so a caller that catches an
    exception from run_episode() still knows how far the episode got."""

    def __init__(self, environment: Environment, agent: Agent, max_steps: int,
                 subscribers: Sequence[Subscriber] = (), pace: FixedRate | None = None,
                 stop: threading.Event | None = None):
        self.environment, self.agent, self.max_steps = environment, agent, max_steps
        self.subscribers, self.pace, self.stop = list(subscribers), pace, stop
        self.steps = 0

    def run_episode(self) -> EpisodeResult:
        env = self.environment
        env.reset()
        self.agent.reset()
        for s in self.subscribers:
            s.on_episode_start()
        self.steps, done, stopped = 0, False, False
        if self.pace:
            self.pace.start()
        while self.steps < self.max_steps:
            if self.stop is not None and self.stop.is_set():
                stopped = True
                break
            obs = env.observation()
            action: np.ndarray | None = None
            if obs is not None:
                action = self.agent.infer(obs)["actions"]
                env.apply_action(action)
            self.steps += 1
            for s in self.subscribers:
                s.on_step(self.steps - 1, obs, action)
            done = env.done()
            if done:
                break
            if self.pace:
                self.pace.wait()
        result = EpisodeResult(self.steps, done, env.success(), stopped)
        for s in self.subscribers:
            s.on_episode_end(result)
        return result
