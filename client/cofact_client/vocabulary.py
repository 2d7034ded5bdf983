"""The request parameters' one definition: their names, defaults, ranges and the named presets.

cofact-serve checks every request against these (`cofact_server.model.params.CofactParams`) and
publishes the ranges in its metadata (`parameter_ranges`); clients build requests and pre-check their
flags from the same names. No torch here: the thin client imports it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

COFACT_KEY = "cofact"  # the request's per-request intervention map
PROMPT_KEY = "prompt"
PARAMETERS = ("mode", "gamma", "beta")  # what a command line sets
COFACT_FIELDS = (*PARAMETERS, "seed", "rtc")  # what a request's cofact map may hold
RTC_FIELDS = ("prefix_actions", "delay", "horizon")  # the cofact.rtc map

DEFAULT_MODE = "opg"
DEFAULT_GAMMA = 2.0  # the paper's table 5
DEFAULT_BETA = 0.15
PARAMETER_RANGES: Mapping[str, tuple[float, float]] = {"gamma": (0.0, 20.0), "beta": (0.0, 1.0)}
MAX_SEED = 2**63 - 1

# The intervention conditions every demo and benchmark compares, at the paper's gamma and beta.
PRESETS: Mapping[str, Mapping[str, Any]] = {
    "none": {"mode": "none", "gamma": 0.0, "beta": 0.0},  # plain pi0.5
    "ccr": {"mode": "none", "gamma": 0.0, "beta": DEFAULT_BETA},
    "opg": {"mode": "opg", "gamma": DEFAULT_GAMMA, "beta": 0.0},
    "opg+ccr": {"mode": "opg", "gamma": DEFAULT_GAMMA, "beta": DEFAULT_BETA},  # CofactVLA
    "cfg": {"mode": "cfg", "gamma": DEFAULT_GAMMA, "beta": 0.0},
}


def preset_flags(name: str) -> list[str]:
    """A preset as cofact-client/cofact-serve flags: ["--mode", "opg", "--gamma", "2.0", "--beta", "0.15"]."""
    return [token for key in PARAMETERS for token in (f"--{key}", str(PRESETS[name][key]))]
