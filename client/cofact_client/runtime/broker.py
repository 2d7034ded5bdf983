"""The chunk broker: a policy that wraps a policy. The server answers a chunk of H actions; the broker
answers one action per step from it and asks again after `replan_steps` (openpi's replan-every-k).

With `delay_steps` D > 0 it simulates inference that takes D steps, as on a robot: the request goes
out from the observation of step t, the current chunk keeps running for D more steps, then the new
chunk takes over at its action D (its first D actions are already in the past). The first chunk
takes over at once: nothing runs while it is computed. Each chunk then needs replan_steps + 2D actions.

Every request can carry what real-time chunking (RTC) needs, `RtcInputs`: the current chunk's actions
not yet executed (n of them: the new chunk's action i runs when the old chunk's remaining action i would
have), the delay in steps (at most n) and the horizon, n: the prefix weights fall to 0 at the end of
the overlap, as in Black et al. 2025 (their H - s), so the guidance covers every action the two chunks
share and a delay longer than replan_steps still fits. `rtc_horizon` H shortens it to min(H, n), never
below the delay: fewer of the old chunk's actions constrain the new one (on the reach world the whole
overlap makes the smoothest seams, but with OPG at gamma 2 it costs success; see bench/bench_rtc.py).
With `send_rtc` they travel in the request's
cofact map as `rtc: {prefix_actions, delay, horizon}` (cofact-serve takes them); without it they are
only kept in `last_rtc`. A request with no chunk to continue (an episode's first) carries none.
RealTimeChunkBroker (realtime.py) sends requests in the background instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cofact_client.rtc_inputs import RtcInputs


class ChunkExhaustedError(RuntimeError):
    """The current chunk ran out while the next one was still being computed (chunks too short for the delay)."""


@dataclass
class Chunk:
    actions: np.ndarray  # [H, D] as the server answered it
    index: int  # the next action to execute
    observed_at: float  # when the observation behind it was taken (the broker's time: steps, or seconds)
    executed: int = 0  # actions executed since it took over

    @property
    def remaining(self) -> np.ndarray:
        return self.actions[self.index:]


def chunk_of(reply: dict[str, Any]) -> np.ndarray:
    chunk = np.asarray(reply["actions"])
    if chunk.ndim != 2 or len(chunk) == 0:
        raise ValueError(f"expected an action chunk [H, D], got shape {chunk.shape}")
    return chunk


class ChunkBroker:
    def __init__(self, policy, replan_steps: int = 5, *, cofact: dict[str, Any] | None = None,
                 request_kwargs: Callable[[int], dict[str, Any]] | None = None, delay_steps: int = 0,
                 send_rtc: bool = False, rtc_horizon: int | None = None,
                 on_request: Callable[[int], None] | None = None):
        """`cofact`: mode/gamma/beta for every request; `request_kwargs(step)`: more for the request made at
        `step` (a noise seed per step); `on_request(step)`: told before each request (progress)."""
        if replan_steps < 1:
            raise ValueError("replan_steps must be >= 1")
        if delay_steps < 0:
            raise ValueError("delay_steps must be >= 0")
        if rtc_horizon is not None and rtc_horizon < 1:
            raise ValueError("rtc_horizon must be >= 1")
        self.rtc_horizon = rtc_horizon
        self.policy, self.replan_steps, self.delay_steps = policy, replan_steps, delay_steps
        self.cofact = dict(cofact or {})
        self.request_kwargs, self.send_rtc, self.on_request = request_kwargs, send_rtc, on_request
        self.reset()

    @property
    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata

    def reset(self) -> None:
        self.step = 0  # actions answered since reset
        self.chunk: Chunk | None = None
        self.requests = self.chunks = 0
        self.infer_s = 0.0  # time spent waiting on the policy
        self.last_reply: dict[str, Any] | None = None
        self.last_rtc: RtcInputs | None = None
        self._pending: tuple[np.ndarray, int] | None = None  # (a computed chunk, the step it was asked at)

    def needs_chunk(self) -> bool:
        c = self.chunk
        return c is None or c.index >= len(c.actions) or c.executed >= self.replan_steps

    def rtc_inputs(self, delay: int) -> RtcInputs | None:
        """What the request about to go out hands RTC: the current chunk's unexecuted actions (None when
        there are none, as for an episode's first request: there is no previous chunk to continue)."""
        if self.chunk is None or len(self.chunk.remaining) == 0:
            return None
        prefix = self.chunk.remaining.copy()
        delay = min(max(0, int(delay)), len(prefix))
        horizon = len(prefix) if self.rtc_horizon is None else max(delay, min(self.rtc_horizon, len(prefix)))
        return RtcInputs(prefix, delay, horizon)

    def request_args(self, delay: int) -> dict[str, Any]:
        kwargs = {**self.cofact, **(self.request_kwargs(self.step) if self.request_kwargs else {})}
        self.last_rtc = self.rtc_inputs(delay)
        if self.send_rtc and self.last_rtc is not None:
            kwargs["rtc"] = self.last_rtc.to_wire()
        if self.on_request:
            self.on_request(self.step)
        self.requests += 1
        return kwargs

    def take_over(self, actions: np.ndarray, index: int, observed_at: float) -> None:
        self.chunk = Chunk(actions, index, observed_at)
        self.chunks += 1

    def next_action(self) -> np.ndarray | None:
        c = self.chunk
        if c is None or c.index >= len(c.actions):
            return None
        action = c.actions[c.index]
        c.index += 1
        c.executed += 1
        self.step += 1
        return action

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self._pending is not None and self.step - self._pending[1] >= self.delay_steps:
            actions, asked_at = self._pending
            self._pending = None
            self.take_over(actions, self.step - asked_at, asked_at)
        if self._pending is None and self.needs_chunk():
            first = self.chunk is None
            kwargs = self.request_args(0 if first else self.delay_steps)
            t0 = time.perf_counter()
            try:
                reply = self.policy.infer(obs, **kwargs)
            finally:
                self.infer_s += time.perf_counter() - t0
            self.last_reply = reply
            actions = chunk_of(reply)
            if first or self.delay_steps == 0:
                self.take_over(actions, 0, self.step)
            else:
                self._pending = (actions, self.step)
        action = self.next_action()
        if action is None:
            raise ChunkExhaustedError(
                f"the chunk of {len(self.chunk.actions)} actions ran out {self.delay_steps} step(s) of simulated "
                f"delay after replanning: chunks need replan_steps + 2 x delay_steps actions "
                f"({self.replan_steps + 2 * self.delay_steps})")
        return {"actions": action}
