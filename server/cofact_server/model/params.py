"""Per-request CofactVLA parameters: what each request asks of the interventions."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from cofact_server.model import guidance
from cofact_server.model.rtc import InvalidRTC, RTCInputs

# Action-level modes (registered in guidance.py). "none" is plain pi0.5; CCR is independent of the
# mode (beta > 0 turns it on).
MODE_CODES = {name: m.code for name, m in guidance.GUIDANCE_MODES.items()}
MAX_GAMMA = 20.0


class InvalidParams(ValueError):
    """A request's CofactVLA parameters are malformed; the message names the field."""


@dataclass(frozen=True)
class CofactParams:
    """mode: action-level intervention; gamma: its scale; beta: CCR strength (0 = CCR off);
    seed: the request's own noise seed (None draws fresh noise). Defaults follow the paper's table 5."""

    mode: str = "opg"
    gamma: float = 2.0
    beta: float = 0.15
    seed: int | None = None
    rtc: RTCInputs | None = field(default=None, compare=False)  # real-time chunking inputs (rtc.py)

    def __post_init__(self) -> None:
        if self.mode not in MODE_CODES:
            raise InvalidParams(f"cofact.mode: unknown mode {self.mode!r}; expected one of {sorted(MODE_CODES)}")
        for name, value, lo, hi in (("gamma", self.gamma, 0.0, MAX_GAMMA), ("beta", self.beta, 0.0, 1.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InvalidParams(f"cofact.{name}: expected a finite number, got {value!r}")
            if not lo <= value <= hi:
                raise InvalidParams(f"cofact.{name}: {value} is outside [{lo}, {hi}]")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)
                                      or not 0 <= self.seed < 2**63):
            raise InvalidParams(f"cofact.seed: expected a non-negative integer or null, got {self.seed!r}")

    @property
    def needs_counterfactual(self) -> bool:
        return self.mode != "none" or self.beta > 0

    @property
    def guides_actions(self) -> bool:
        return self.mode != "none"

    def updated(self, overrides: Mapping[str, Any] | None) -> CofactParams:
        """These parameters with the given fields replaced; unknown fields are an error."""
        if not overrides:
            return self
        unknown = set(overrides) - {"mode", "gamma", "beta", "seed", "rtc"}
        if unknown:
            raise InvalidParams(f"cofact: unknown field(s) {sorted(unknown)}; expected mode, gamma, beta, seed, rtc")
        values = dict(overrides)
        if values.get("rtc") is not None and not isinstance(values["rtc"], RTCInputs):
            try:
                values["rtc"] = RTCInputs.from_wire(values["rtc"])
            except InvalidRTC as exc:
                raise InvalidParams(str(exc)) from None
        for name in ("gamma", "beta"):
            if isinstance(values.get(name), int) and not isinstance(values.get(name), bool):
                values[name] = float(values[name])
        return replace(self, **values)


PLAIN = CofactParams(mode="none", gamma=0.0, beta=0.0)
