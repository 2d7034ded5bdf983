"""Loading and saving lerobot-format pi0.5 checkpoint directories, verified.

A checkpoint directory holds config.json, model.safetensors, policy_preprocessor.json and
policy_postprocessor.json (with their state files) and, for offline use, tokenizer/. lerobot's
own from_pretrained returns a randomly initialised model when weights are missing or do not
match; load_policy instead refuses to return anything it did not fully load.
"""

from __future__ import annotations

import copy
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import lerobot.policies.pi05  # noqa: F401  (registers the pi05 processor steps)
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline, TokenizerProcessorStep
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from safetensors import SafetensorError
from safetensors import safe_open
from safetensors.torch import load_file

from cofact_server.lerobot_policy import (CofactPI05Config, CofactPI05Policy, load_tokenizer,  # noqa: F401
                                         make_processors)

PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
TOKENIZER_DIR = "tokenizer"
# What a training run recorded about its environment (cofact-train-reach: the world), for clients.
TRAINING_RECORD = "cofact_world.json"
BUNDLED_TINY = Path(__file__).parent / "checkpoints" / "tiny"
# Checkpoints shipped in the package, by name: "tiny" (random weights, every code path at CPU speed),
# "reach" (CofactVLA fine-tuned on the confounded reaching world) and "reach-control" (plain pi0.5 trained
# without the confounder: the benchmark's calibration).
BUNDLED = {"tiny": BUNDLED_TINY, "reach": BUNDLED_TINY.parent / "reach",
           "reach-control": BUNDLED_TINY.parent / "reach-control"}


def resolve_checkpoint(path: str | Path | None) -> Path:
    """A checkpoint directory, or the bundled one of that name (default: tiny)."""
    if path is None:
        return BUNDLED_TINY
    if str(path) in BUNDLED and not Path(path).exists():
        return BUNDLED[str(path)]
    return Path(path)


def training_record(path: str | Path) -> dict[str, Any] | None:
    """The checkpoint's TRAINING_RECORD, or None when it has none (or an unreadable one, with a warning)."""
    record = Path(path) / TRAINING_RECORD
    try:
        return json.loads(record.read_text()) if record.is_file() else None
    except (OSError, json.JSONDecodeError):
        logging.getLogger(__name__).warning("%s: unreadable, ignored", record)
        return None


class CheckpointError(RuntimeError):
    """A checkpoint directory cannot be loaded as it is; the message says what is wrong."""


@dataclass
class LoadedPolicy:
    policy: PI05Policy
    preprocessor: PolicyProcessorPipeline
    postprocessor: PolicyProcessorPipeline
    path: Path

    @property
    def tokenizer(self):
        for step in self.preprocessor.steps:
            if isinstance(step, TokenizerProcessorStep):
                return step.input_tokenizer
        raise CheckpointError(f"{self.path}: the preprocessor has no tokenizer step")


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def default_dtype(device: str) -> str:
    return "bfloat16" if str(device).startswith("cuda") else "float32"


def save_checkpoint(policy: PI05Policy, preprocessor, postprocessor, tokenizer, directory: str | Path) -> Path:
    from cofact_server.tokenizer import save_tokenizer

    directory = Path(directory)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    if tokenizer is not None:
        save_tokenizer(tokenizer, directory / TOKENIZER_DIR)
    return directory


def _read_config(path: Path) -> PI05Config:
    config_file = path / "config.json"
    if not config_file.is_file():
        raise CheckpointError(f"{path}: no config.json; is this a lerobot checkpoint directory?")
    try:
        kind = json.loads(config_file.read_text()).get("type")
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_file}: not valid JSON ({exc})") from exc
    if kind not in ("pi05", "cofact_pi05"):
        raise CheckpointError(f"{config_file}: policy type {kind!r} is not pi0.5 (expected 'pi05' or 'cofact_pi05')")
    return PreTrainedConfig.from_pretrained(path, local_files_only=True)


def build_policy(config: PI05Config) -> PI05Policy:
    cls = CofactPI05Policy if isinstance(config, CofactPI05Config) else PI05Policy
    return cls(config)


def _read_weights(weights_file: Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    if not weights_file.is_file():
        raise CheckpointError(f"{weights_file.parent}: model.safetensors is missing; refusing to run a randomly initialised model")
    try:
        if device == "meta":  # shapes only, from the header
            with safe_open(str(weights_file), "pt") as f:
                return {k: torch.empty(f.get_slice(k).get_shape(), device="meta") for k in f.keys()}
        return load_file(str(weights_file))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights_file}: cannot be read as safetensors ({exc})") from exc


def _verify_shapes(config: PI05Config, weights_file: Path) -> None:
    """Check the file's tensor names and shapes against a shapes-only (meta) build of the model,
    before spending the time and memory of building the real one."""
    meta_config = copy.deepcopy(config)
    meta_config.device = "meta"
    with torch.device("meta"):
        meta_policy = build_policy(meta_config)
    _check_state(meta_policy, _read_weights(weights_file, device="meta"), weights_file, check_missing=False)


def _load_weights(policy: PI05Policy, weights_file: Path) -> None:
    state = _read_weights(weights_file)
    state = _check_state(policy, state, weights_file, check_missing=True)
    policy.load_state_dict(state, strict=False)


def _check_state(policy: PI05Policy, state: dict[str, torch.Tensor], weights_file: Path,
                 check_missing: bool) -> dict[str, torch.Tensor]:
    # lerobot's own key migration for older pi0.5 checkpoints (it warns on every vision key), then its "model." prefix.
    logging.disable(logging.WARNING)
    try:
        state = policy._fix_pytorch_state_dict_keys(state, policy.config)  # noqa: SLF001
    finally:
        logging.disable(logging.NOTSET)
    state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}
    expected = policy.state_dict()
    mismatched = [f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
                  for k, v in state.items() if k in expected and tuple(v.shape) != tuple(expected[k].shape)]
    if mismatched:
        raise CheckpointError(f"{weights_file}: {len(mismatched)} tensor(s) do not match the configured model, "
                              f"e.g. {mismatched[:3]}; were the model dimensions in config.json changed?")
    unexpected = [k for k in state if k not in expected]
    missing = [k for k in expected if k not in state and not _is_tied_alias(policy, k, state)] if check_missing else []
    if missing or unexpected:
        raise CheckpointError(f"{weights_file}: {len(missing)} missing and {len(unexpected)} unexpected tensor(s), "
                              f"e.g. missing {missing[:3]}, unexpected {unexpected[:3]}")
    return state


def _is_tied_alias(policy: PI05Policy, key: str, state: dict[str, torch.Tensor]) -> bool:
    """A missing key is fine when it shares storage with a loaded one (tied embeddings)."""
    params = dict(policy.named_parameters(remove_duplicate=False))
    if key not in params:
        return False
    ptr = params[key].data_ptr()
    return any(name in state and p.data_ptr() == ptr for name, p in params.items() if name != key)


def load_policy(path: str | Path | None = None, device: str | None = None, dtype: str | None = None) -> LoadedPolicy:
    """Load and verify a pi0.5 checkpoint directory or bundled name (default: the bundled tiny checkpoint)."""
    path = resolve_checkpoint(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a directory")
    device = device or default_device()
    config = _read_config(path)
    config.device = device
    config.dtype = dtype or default_dtype(device)
    _verify_shapes(config, path / "model.safetensors")
    policy = build_policy(config)
    _load_weights(policy, path / "model.safetensors")
    policy.to(device).eval()
    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: {name} is missing")
    pre_overrides: dict[str, Any] = {"device_processor": {"device": device}}
    if (path / TOKENIZER_DIR).is_dir():
        pre_overrides["tokenizer_processor"] = {"tokenizer_name": str(path / TOKENIZER_DIR)}
    elif isinstance(config, CofactPI05Config):  # e.g. lerobot-train's output: the config names the tokenizer
        try:
            pre_overrides["tokenizer_processor"] = {"tokenizer": load_tokenizer(config)}
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{path}: no {TOKENIZER_DIR}/ and the configured tokenizer cannot be loaded ({exc})") from exc
    preprocessor = PolicyProcessorPipeline.from_pretrained(path, config_filename=PREPROCESSOR_FILE,
                                                           overrides=pre_overrides)
    postprocessor = PolicyProcessorPipeline.from_pretrained(
        path, config_filename=POSTPROCESSOR_FILE, to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action)
    return LoadedPolicy(policy, preprocessor, postprocessor, path)
