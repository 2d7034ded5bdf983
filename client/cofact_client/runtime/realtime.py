"""The chunk broker for a robot that cannot wait: the next request goes out in the background while the
current chunk keeps running. When it arrives the new chunk takes over at once, at the action matching
the time since its observation was taken (a slow reply does not replay the past); the rest of the old
chunk is dropped. A failed request drops the current chunk too (the robot holds), and is told to
`on_error`; infer() answers None whenever no action is ready."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cofact_client.runtime.broker import ChunkBroker, chunk_of

STEP_EPS = 1e-6  # elapsed / period is a float: 0.3 s at 10 Hz must be 3 steps, not 2.9999


class RealTimeChunkBroker(ChunkBroker):
    def __init__(self, policy, replan_steps: int, period_s: float, *, clock: Callable[[], float] = time.monotonic,
                 cofact: dict[str, Any] | None = None, request_kwargs: Callable[[int], dict[str, Any]] | None = None,
                 send_rtc: bool = False, rtc_horizon: int | None = None,
                 on_error: Callable[[Exception], None] | None = None):
        self.period_s, self.clock, self.on_error = period_s, clock, on_error
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        super().__init__(policy, replan_steps, cofact=cofact, request_kwargs=request_kwargs, send_rtc=send_rtc,
                         rtc_horizon=rtc_horizon)

    def reset(self) -> None:
        self.wait_idle()
        super().reset()
        self.errors = 0
        self.delay_estimate = 0  # steps the last reply took to arrive: RTC's delay for the next request
        self.latencies_s: list[float] = []  # each reply's round trip, from its observation to its arrival
        self.delays: list[int] = []  # each reply's take-over index: the steps that passed while it was computed
        self._arrived: tuple[float, dict[str, Any]] | None = None
        self._error: Exception | None = None

    @property
    def busy(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_idle(self, timeout_s: float | None = None) -> bool:
        """Wait for the request in flight (if any); True when none is left."""
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout_s)
        return not self.busy

    def steps_since(self, t: float, now: float) -> int:
        return int((now - t) / self.period_s + STEP_EPS)

    def drop_chunk(self) -> None:
        """Stop following the current chunk (too old to execute); the next step asks for a new one."""
        self.chunk = None

    def _request(self, obs: dict[str, Any], observed_at: float) -> None:
        kwargs = self.request_args(self.delay_estimate)

        def run() -> None:
            t0 = time.perf_counter()
            try:
                reply = self.policy.infer(obs, **kwargs)
                chunk_of(reply)
                with self._lock:
                    self._arrived = (observed_at, reply)
            except Exception as exc:  # noqa: BLE001  (handed to the loop's thread at its next step)
                with self._lock:
                    self._error = exc
            finally:
                with self._lock:
                    self.infer_s += time.perf_counter() - t0

        self._thread = threading.Thread(target=run, daemon=True, name="chunk-request")
        self._thread.start()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        now = self.clock()
        with self._lock:
            error, self._error = self._error, None
            arrived, self._arrived = self._arrived, None
        if error is not None:  # the server is gone or failing: stop following the old chunk now
            self.errors += 1
            self.chunk = None
            if self.on_error:
                self.on_error(error)
        if arrived is not None:  # take over at the seam, skipping what is already in the past
            observed_at, reply = arrived
            self.last_reply = reply
            skip = self.steps_since(observed_at, now)
            self.delay_estimate = max(0, math.ceil((now - observed_at) / self.period_s - STEP_EPS))
            self.latencies_s.append(now - observed_at)
            self.delays.append(skip)
            self.take_over(np.asarray(reply["actions"]), skip, observed_at)
        if self.needs_chunk() and not self.busy:
            self._request(obs, now)
        return {"actions": self.next_action()}
