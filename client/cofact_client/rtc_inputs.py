"""One request's real-time chunking inputs (`cofact.rtc` on the wire): the type clients build (the chunk
brokers) and the server parses and checks (`cofact_server.model.engine.rtc`), in one place. Pure NumPy: the
thin client imports it without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cofact_client.arrays import ArrayError, numeric_array
from cofact_client.vocabulary import RTC_FIELDS


class InvalidRTC(ValueError):
    """A request's RTC inputs do not fit this checkpoint; the message names the field."""


@dataclass(frozen=True, eq=False)
class RtcInputs:
    """One request's RTC inputs."""

    prefix_actions: np.ndarray  # [n, action_dim] float32, unnormalised: the previous chunk's actions not yet executed
    delay: int  # actions of the prefix that will have run when the new chunk arrives
    horizon: int  # the prefix weights fall to 0 here (lerobot's execution_horizon)

    def to_wire(self) -> dict[str, Any]:
        return {"prefix_actions": np.asarray(self.prefix_actions, np.float32), "delay": int(self.delay),
                "horizon": int(self.horizon)}

    @classmethod
    def from_wire(cls, value: object) -> RtcInputs:
        """From the request's `cofact.rtc` map {prefix_actions, delay, horizon}; InvalidRTC names what is wrong."""
        if not isinstance(value, dict):
            raise InvalidRTC("cofact.rtc: expected a map of prefix_actions, delay, horizon, "
                             f"got {type(value).__name__}")
        unknown = set(value) - set(RTC_FIELDS)
        missing = set(RTC_FIELDS) - set(value)
        if unknown or missing:
            raise InvalidRTC(f"cofact.rtc: expected prefix_actions, delay, horizon"
                             f"{'; unknown ' + ', '.join(sorted(unknown)) if unknown else ''}"
                             f"{'; missing ' + ', '.join(sorted(missing)) if missing else ''}")
        for name in ("delay", "horizon"):
            v = value[name]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise InvalidRTC(f"cofact.rtc.{name}: expected a whole number of steps, got {v!r}")
        try:
            actions = numeric_array(value["prefix_actions"], "cofact.rtc.prefix_actions").astype(np.float32)
        except ArrayError as exc:
            raise InvalidRTC(f"{exc} (an [n, action_dim] array)") from None
        return cls(actions, int(value["delay"]), int(value["horizon"]))

    def describe(self) -> dict[str, int]:
        return {"prefix_len": int(self.prefix_actions.shape[0]), "delay": self.delay, "horizon": self.horizon}

    def check(self, action_dim: int, chunk_size: int) -> RtcInputs:
        """These inputs, if they fit a checkpoint with this action size and chunk; else InvalidRTC naming the field."""
        a = self.prefix_actions
        if a.ndim != 2 or a.shape[1] != action_dim or not 1 <= a.shape[0] <= chunk_size:
            raise InvalidRTC(f"cofact.rtc.prefix_actions: expected [n, {action_dim}] with 1 <= n <= {chunk_size} "
                             f"(the not-yet-executed actions of the previous chunk), got shape {list(a.shape)}")
        if not np.isfinite(a).all():
            raise InvalidRTC("cofact.rtc.prefix_actions: contains NaN or infinity")
        if not 1 <= self.horizon <= chunk_size:
            raise InvalidRTC(f"cofact.rtc.horizon: {self.horizon} is outside [1, {chunk_size}] "
                             f"(this checkpoint's chunk is {chunk_size} actions)")
        if self.delay >= chunk_size:
            raise InvalidRTC(f"cofact.rtc.delay: {self.delay} steps is not shorter than this checkpoint's chunk of "
                             f"{chunk_size} actions, so no action of the new chunk would be left to run")
        if not 0 <= self.delay <= self.horizon:
            raise InvalidRTC(f"cofact.rtc.delay: {self.delay} is outside [0, horizon = {self.horizon}]")
        if self.delay > a.shape[0]:
            raise InvalidRTC(f"cofact.rtc.delay: {self.delay} steps but only {a.shape[0]} prefix actions were sent")
        return self
