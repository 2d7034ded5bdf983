"""The sizes a checkpoint's config.json may declare, checked when it is read (so by --check and before a server
starts): a value lerobot's own config accepts but no model can run with (chunk_size 10**12, num_inference_steps 0,
a state of shape [0]) is a CheckpointError naming the field, not a failure at warm-up."""

from __future__ import annotations

from pathlib import Path

from lerobot.utils.constants import ACTION, OBS_STATE

from cofact_server.model.lerobot_type.locate import CheckpointError

MAX_CHUNK_SIZE = 1024  # actions per chunk (pi0.5's published checkpoints: 50)
MAX_INFERENCE_STEPS = 1000  # Euler steps (published: 10)


def check_config_sizes(config, config_file: Path) -> None:
    """Raises CheckpointError for the first size out of range, naming the field and its range."""
    _whole(config_file, "chunk_size", config.chunk_size, 1, MAX_CHUNK_SIZE)
    _whole(config_file, "n_action_steps", config.n_action_steps, 1, config.chunk_size)
    _whole(config_file, "num_inference_steps", config.num_inference_steps, 1, MAX_INFERENCE_STEPS)
    for features, key, bound in ((config.input_features, OBS_STATE, "max_state_dim"),
                                 (config.output_features, ACTION, "max_action_dim")):
        if key in features:
            _vector(config_file, key, features[key].shape, getattr(config, bound), bound)
    for key, feature in config.image_features.items():
        shape = list(feature.shape)
        if len(shape) != 3 or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in shape):
            raise CheckpointError(f"{config_file}: input feature {key} has shape {shape}; an image feature is "
                                  "[3, height, width] with positive sides")


def _whole(config_file: Path, name: str, value, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise CheckpointError(f"{config_file}: {name} is {value!r}; it must be a whole number in [{lo}, {hi}]")


def _vector(config_file: Path, key: str, shape, most: int, bound: str) -> None:
    dims = list(shape)
    if len(dims) != 1 or isinstance(dims[0], bool) or not isinstance(dims[0], int) or not 1 <= dims[0] <= most:
        raise CheckpointError(f"{config_file}: feature {key} has shape {dims}; it must be [n] with "
                              f"1 <= n <= {bound} ({most})")
