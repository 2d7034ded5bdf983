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

# The interventions by name: one meaning everywhere (a cofact-client --mode, lerobot's --policy.cofact_mode, a PiPer
# trial's mode, a report's row). Each name pins the server mode, gamma and beta it stands for: the paper's gamma and
# beta for the parts it turns on, 0 for the parts it leaves off, whatever a server's or a config's defaults are.
PRESETS: Mapping[str, Mapping[str, Any]] = {
    "none": {"mode": "none", "gamma": 0.0, "beta": 0.0},  # plain pi0.5
    "ccr": {"mode": "none", "gamma": 0.0, "beta": DEFAULT_BETA},  # CCR alone
    "opg": {"mode": "opg", "gamma": DEFAULT_GAMMA, "beta": 0.0},  # OPG alone
    "opg+ccr": {"mode": "opg", "gamma": DEFAULT_GAMMA, "beta": DEFAULT_BETA},  # CofactVLA
    "cfg": {"mode": "cfg", "gamma": DEFAULT_GAMMA, "beta": 0.0},
    "add": {"mode": "add", "gamma": DEFAULT_GAMMA, "beta": 0.0},  # table 3's baselines
    "sub": {"mode": "sub", "gamma": DEFAULT_GAMMA, "beta": 0.0},
}
INTERVENTIONS = tuple(PRESETS)


def preset_flags(name: str) -> list[str]:
    """A preset as cofact-client/cofact-serve flags: ["--mode", "opg", "--gamma", "2.0", "--beta", "0.15"]."""
    return [token for key in PARAMETERS for token in (f"--{key}", str(PRESETS[name][key]))]


class UnknownIntervention(ValueError):
    """A name that is none of INTERVENTIONS; the message lists them."""


def uses(name: str) -> tuple[str, ...]:
    """The strengths an intervention turns on: "gamma" where it guides the actions, "beta" where it has CCR."""
    preset = _preset(name)
    return tuple(k for k, on in (("gamma", preset["mode"] != "none"), ("beta", preset["beta"] > 0)) if on)


def intervention_params(name: str, gamma: float | None = None, beta: float | None = None) -> dict[str, Any]:
    """The server mode, gamma and beta of a named intervention. `gamma` and `beta` are strengths: they replace the
    name's own value only for a part the name turns on (a guided mode's gamma, CCR's beta); the parts it leaves off
    stay 0, so "none" is plain pi0.5 and "opg" has no CCR whatever strengths come with them (lerobot's config, whose
    saved values and command line are merged before it sees them; a trial series, whose --gamma/--beta apply to all
    its modes)."""
    params = dict(_preset(name))
    used = uses(name)
    for key, value in (("gamma", gamma), ("beta", beta)):
        if value is not None and key in used:
            params[key] = float(value)
    return params


def _preset(name: str) -> Mapping[str, Any]:
    if name not in PRESETS:
        raise UnknownIntervention(f"{name!r} is not an intervention; expected one of {', '.join(INTERVENTIONS)}")
    return PRESETS[name]


def intervention_label(mode: str | None, gamma: float | None, beta: float | None) -> str:
    """The name of the intervention these applied parameters are, for records and report rows: the preset's name when
    they are exactly a preset's, else the name of its parts with the values ("opg+ccr (gamma 3, beta 0.15)"). Two
    different parameter sets never get the same label."""
    if mode is None or gamma is None or beta is None:
        return f"{mode or '?'} (parameters unknown)"
    applied = {"mode": mode, "gamma": float(gamma), "beta": float(beta)}
    for name, preset in PRESETS.items():
        if dict(preset) == applied:
            return name
    parts = ("ccr" if mode == "none" else f"{mode}+ccr") if beta > 0 else mode
    return f"{parts} (gamma {float(gamma):g}, beta {float(beta):g})"
