"""`cofact-serve --stats SOURCE`: normalisation statistics for a checkpoint that ships none (lerobot/pi05_base), from
a LeRobotDataset: its directory, its meta/stats.json, or its hub id (a dataset repository, through huggingface_hub,
so HF_HUB_OFFLINE and the cache apply). Checked feature by feature against what the checkpoint normalises.

A statistic shorter than the checkpoint's feature is accepted only under pi0.5's padding convention: the feature is
as long as max_state_dim / max_action_dim (pi05_base's 32), and lerobot (pad_vector to max_state_dim before the
state is discretised, up to lerobot 0.4) and openpi (LiberoInputs: pad_to_dim(state, action_dim)) zero-pad a
shorter robot state and action up to it. The padded dimensions get statistics under which 0 normalises to 0 and
back, so a zero-padded state is normalised and then padded, as openpi's Normalize then PadStatesAndActions does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_STATE

from cofact_server.model.lerobot_type import hub

STATS_FILE = "meta/stats.json"  # lerobot.datasets.utils.STATS_PATH
# The statistics each normalisation mode needs (lerobot's NormalizerProcessorStep).
REQUIRED_STATS = {"QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90"), "MEAN_STD": ("mean", "std"),
                  "MIN_MAX": ("min", "max"), "IDENTITY": ()}
# Per statistic, the value of a padded dimension: 0 normalises to 0 (quantile/min-max map [-1, 1] onto itself).
PAD_VALUE = {"q01": -1.0, "q99": 1.0, "q10": -1.0, "q90": 1.0, "min": -1.0, "max": 1.0, "mean": 0.0, "std": 1.0}


class StatsError(ValueError):
    """Statistics that cannot be had or do not fit the checkpoint; the message names the feature."""


def load_stats(source: str) -> dict[str, dict[str, np.ndarray]]:
    """{feature: {statistic: array}} from a dataset directory, a stats.json file or a hub dataset id[@revision]."""
    path = Path(source)
    file = path / STATS_FILE if path.is_dir() else path
    if not path.exists():
        repo = hub.parse_repo_id(source)
        if repo is None:
            raise StatsError(f"--stats {source}: no such file or directory, and not a hub dataset id (org/name)")
        try:
            file = hub.snapshot(*repo, allow_patterns=[STATS_FILE], what="dataset", repo_type="dataset") / STATS_FILE
        except hub.HubError as exc:
            raise StatsError(f"--stats {exc}") from None
    if not file.is_file():
        raise StatsError(f"--stats {source}: no {STATS_FILE} (a LeRobotDataset directory holds one)")
    try:
        raw = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StatsError(f"--stats {file}: not readable as JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise StatsError(f"--stats {file}: expected a JSON object of feature -> statistics")
    numeric = (list, float, int)
    return {feature: {k: np.asarray(v, dtype=np.float32) for k, v in values.items() if isinstance(v, numeric)}
            for feature, values in raw.items() if isinstance(values, dict)}


def normalised_features(config) -> dict[str, tuple[str, int, int]]:
    """{feature: (mode, its dimension, the dimension its statistics may pad to)} for the state and action."""
    out = {}
    for feature, kind, features, padded in ((OBS_STATE, "STATE", config.input_features, config.max_state_dim),
                                            (ACTION, "ACTION", config.output_features, config.max_action_dim)):
        mode = config.normalization_mapping.get(kind)
        mode = str(getattr(mode, "value", mode))
        if feature in features and mode != "IDENTITY":
            out[feature] = (mode, features[feature].shape[0], padded)
    return out


def checked_stats(config, stats: dict[str, dict[str, np.ndarray]], source: str) -> dict[str, dict[str, np.ndarray]]:
    """The statistics of the checkpoint's normalised features, checked (and padded where the convention says so)."""
    out = {}
    for feature, (mode, dim, padded_dim) in normalised_features(config).items():
        need = REQUIRED_STATS.get(mode, ())
        if feature not in stats:
            raise StatsError(f"--stats {source}: no statistics for {feature} (the checkpoint normalises it with "
                             f"{mode}: needs {', '.join(need)}; it has {sorted(stats)})")
        missing = [k for k in need if k not in stats[feature]]
        if missing:
            raise StatsError(f"--stats {source}: {feature} lacks {missing} (the checkpoint normalises it with {mode})")
        values = {}
        for k in need:
            v = stats[feature][k].reshape(-1)
            if v.shape[0] != dim and not (v.shape[0] < dim == padded_dim):
                rule = (f"or shorter, zero-padded to {dim}" if dim == padded_dim else
                        f"the checkpoint's {feature} is not padded (max dim {padded_dim})")
                raise StatsError(f"--stats {source}: {feature}.{k} has {v.shape[0]} values; the checkpoint's {feature} "
                                 f"has {dim} ({rule})")
            values[k] = np.concatenate([v, np.full(dim - v.shape[0], PAD_VALUE[k], np.float32)])
        out[feature] = values
    return out


def stats_overrides(config, stats: dict[str, dict[str, np.ndarray]]) -> tuple[dict, dict]:
    """(preprocessor, postprocessor) overrides that put the statistics into lerobot's normaliser steps (a published
    checkpoint without statistics also saves them with no features: they are given the config's)."""
    features = {**config.input_features, **config.output_features}
    return ({"normalizer_processor": {"stats": stats, "features": features}},
            {"unnormalizer_processor": {"stats": {ACTION: stats[ACTION]} if ACTION in stats else {},
                                        "features": dict(config.output_features)}})
