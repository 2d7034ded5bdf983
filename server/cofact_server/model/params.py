"""Per-request CofactVLA parameters: what each request asks of the interventions."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from cofact_client.rtc_inputs import InvalidRTC, RtcInputs
from cofact_client.vocabulary import (
    COFACT_FIELDS,
    DEFAULT_BETA,
    DEFAULT_GAMMA,
    DEFAULT_MODE,
    MAX_SEED,
    PARAMETER_RANGES,
)
from cofact_server.model.method import guidance

# Action-level modes (registered in guidance.py). "none" is plain pi0.5; CCR is independent of the
# mode (beta > 0 turns it on).
MODE_CODES = {name: m.code for name, m in guidance.GUIDANCE_MODES.items()}
MAX_GAMMA = PARAMETER_RANGES["gamma"][1]


class InvalidParams(ValueError):
    """A request's CofactVLA parameters are malformed; the message names the field."""


@dataclass(frozen=True)
class CofactParams:
    """mode: action-level intervention; gamma: its scale; beta: CCR strength (0 = CCR off);
    seed: the request's own noise seed (None draws fresh noise). Defaults follow the paper's table 5."""

    mode: str = DEFAULT_MODE
    gamma: float = DEFAULT_GAMMA
    beta: float = DEFAULT_BETA
    seed: int | None = None
    rtc: RtcInputs | None = field(default=None, compare=False)  # real-time chunking inputs (rtc.py)

    def __post_init__(self) -> None:
        if not isinstance(self.mode, str):
            raise InvalidParams(f"cofact.mode: expected a mode name, got {type(self.mode).__name__}")
        if self.mode not in MODE_CODES:
            raise InvalidParams(f"cofact.mode: unknown mode {self.mode!r}; expected one of {sorted(MODE_CODES)}")
        # numpy scalars count as numbers (numpy registers them as numbers.Real / numbers.Integral) and are kept as
        # Python floats and ints, so replies and logs carry plain numbers
        for name, value in (("gamma", self.gamma), ("beta", self.beta)):
            lo, hi = PARAMETER_RANGES[name]
            if _is_bool(value) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise InvalidParams(f"cofact.{name}: expected a finite number, got {value!r}")
            if not lo <= value <= hi:
                raise InvalidParams(f"cofact.{name}: {value} is outside [{lo}, {hi}]")
            object.__setattr__(self, name, float(value))
        if self.seed is not None:
            if _is_bool(self.seed) or not isinstance(self.seed, numbers.Integral) or not 0 <= self.seed <= MAX_SEED:
                raise InvalidParams(f"cofact.seed: expected a non-negative integer or null, got {self.seed!r}")
            object.__setattr__(self, "seed", int(self.seed))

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
        unknown = set(overrides) - set(COFACT_FIELDS)
        if unknown:
            raise InvalidParams(f"cofact: unknown field(s) {sorted(unknown)}; expected {', '.join(COFACT_FIELDS)}")
        values = dict(overrides)
        if values.get("rtc") is not None and not isinstance(values["rtc"], RtcInputs):
            try:
                values["rtc"] = RtcInputs.from_wire(values["rtc"])
            except InvalidRTC as exc:
                raise InvalidParams(str(exc)) from None
        return replace(self, **values)


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


PLAIN = CofactParams(mode="none", gamma=0.0, beta=0.0)
