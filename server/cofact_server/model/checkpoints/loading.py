"""Loading and saving lerobot-format pi0.5 checkpoint directories, verified.

A checkpoint directory holds config.json, model.safetensors, policy_preprocessor.json and
policy_postprocessor.json (with their state files) and, for offline use, tokenizer/. lerobot's
own from_pretrained returns a randomly initialised model when weights are missing or do not
match; load_policy instead refuses to return anything it did not fully load.

The model is built with its parameters on the meta device (no memory, no initialisation time) and
the weights are then assigned into it, so a 3.35 B-parameter pi0.5 is never held twice.
"""

from __future__ import annotations

import copy
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lerobot.policies.pi05  # noqa: F401  (registers the pi05 processor steps)
import torch
from draccus.utils import DraccusException
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from safetensors import SafetensorError, safe_open

from cofact_server.model.checkpoints.config_limits import check_config_sizes
from cofact_server.model.checkpoints.prompt_tokenizer import (
    PREPROCESSOR_FILE,
    TOKENIZER_DIR,
    TokenizerNotFound,
    resolve_tokenizer,
    tokenizer_step_name,
)
from cofact_server.model.checkpoints.rotary import keep_rotary_float32
from cofact_server.model.checkpoints.stats_source import StatsError, checked_stats, load_stats, stats_overrides
from cofact_server.model.engine.loaded_policy import LoadedPolicy
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config
from cofact_server.model.lerobot_type.locate import (  # noqa: F401  (BUNDLED, resolve_checkpoint re-exported: callers import them from here)
    BUNDLED,
    BUNDLED_TINY,
    CheckpointError,
    resolve_checkpoint,
)
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.lerobot_type.processor_cofact_pi05 import WORD_TOKENIZER_STEP, word_vocab_size
from cofact_server.model.lerobot_type.word_tokenizer import save_tokenizer

POSTPROCESSOR_FILE = "policy_postprocessor.json"
# What a training run recorded about its environment (cofact-train-reach: the world), for clients.
TRAINING_RECORD = "cofact_world.json"
log = logging.getLogger(__name__)


def training_record(path: str | Path) -> dict[str, Any] | None:
    """The checkpoint's TRAINING_RECORD, or None when it has none (or an unreadable one, with a warning)."""
    record = Path(path) / TRAINING_RECORD
    try:
        return json.loads(record.read_text()) if record.is_file() else None
    except (OSError, json.JSONDecodeError):
        logging.getLogger(__name__).warning("%s: unreadable, ignored", record)
        return None


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def default_dtype(device: str) -> str:
    return "bfloat16" if str(device).startswith("cuda") else "float32"


def save_checkpoint(policy: PI05Policy, preprocessor, postprocessor, tokenizer, directory: str | Path) -> Path:
    directory = Path(directory)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    if tokenizer is not None:
        save_tokenizer(tokenizer, directory / TOKENIZER_DIR)
    return directory


def make_portable(directory: str | Path) -> bool:
    """Rewrite a small checkpoint's tokenizer step that names a tokenizer directory (an absolute path of the
    machine that wrote it, or none at all) as the word-level step, when the tokenizer is the offline word-level one
    of the config's vocabulary: the step then rebuilds it and lerobot's own make_pre_post_processors loads the
    checkpoint anywhere. -> whether the file changed."""
    directory = Path(directory)
    config = _read_config(directory)
    pre_file = directory / PREPROCESSOR_FILE
    pre = json.loads(pre_file.read_text())
    step = next((s for s in pre.get("steps", []) if s.get("registry_name") == "tokenizer_processor"), None)
    if step is None:
        return False
    try:
        tokenizer, _ = resolve_tokenizer(directory, config)
    except TokenizerNotFound:
        return False
    vocab_size = word_vocab_size(config, tokenizer)
    if vocab_size is None:
        return False
    step["registry_name"] = WORD_TOKENIZER_STEP
    step["config"].pop("tokenizer_name", None)
    step["config"]["vocab_size"] = vocab_size
    pre_file.write_text(json.dumps(pre, indent=2))
    return True


def _read_config(path: Path) -> PI05Config:
    config_file = path / "config.json"
    if not config_file.is_file():
        raise CheckpointError(f"{path}: no config.json; is this a lerobot checkpoint directory?")
    try:
        raw = json.loads(config_file.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_file}: not valid JSON ({exc})") from exc
    if not isinstance(raw, dict):
        raise CheckpointError(f"{config_file}: expected a JSON object (a lerobot policy config), "
                              f"got a JSON {type(raw).__name__}")
    kind = raw.get("type")
    if kind not in ("pi05", "cofact_pi05"):
        raise CheckpointError(f"{config_file}: policy type {kind!r} is not pi0.5 (expected 'pi05' or 'cofact_pi05')")
    try:
        config = PreTrainedConfig.from_pretrained(path, local_files_only=True)
    except DraccusException as exc:  # the config's own check (chunk_size: 0, ...), wrapped by draccus
        reason = exc.__cause__ or exc
        raise CheckpointError(f"{config_file}: {type(reason).__name__}: {' '.join(str(reason).split())}") from exc
    check_config_sizes(config, config_file)
    return config


def build_policy(config: PI05Config) -> PI05Policy:
    cls = CofactPI05Policy if isinstance(config, CofactPI05Config) else PI05Policy
    return cls(config)


def build_empty_policy(config: PI05Config) -> PI05Policy:
    """The policy with its parameters on the meta device and its buffers (rotary frequencies, position
    ids) computed on the CPU: lerobot's own construction, at no memory cost, ready for assign-loading."""
    from accelerate import init_empty_weights

    empty_config = copy.deepcopy(config)
    empty_config.device = None  # lerobot ends its constructor with .to(config.device): None keeps things in place
    log.debug("building the %s model on the meta device", config.type)
    with init_empty_weights(include_buffers=False):
        return build_policy(empty_config)


@dataclass(frozen=True)
class VerifiedModel:
    """A policy built on the meta device whose weights file was checked against it (names and shapes): what the
    pre-serve check hands the load, so the model is built once and the file verified once."""

    policy: PI05Policy = field(repr=False)
    weights_file: Path
    dtype: str
    file_names: dict[str, str] = field(repr=False)  # {canonical name in the model: name in the file}


def verified_empty_model(path: Path, config: PI05Config) -> VerifiedModel:
    """The meta-device policy for `config`, its weights file verified against it."""
    policy = build_empty_policy(config)
    weights = path / "model.safetensors"
    return VerifiedModel(policy, weights, str(config.dtype), verify_weights(policy, weights))


def _weights_header(weights_file: Path) -> dict[str, tuple[int, ...]]:
    """Tensor names and shapes from the safetensors header (nothing is read but the header)."""
    if not weights_file.is_file():
        raise CheckpointError(f"{weights_file.parent}: model.safetensors is missing; "
                              "refusing to run a randomly initialised model")
    try:
        with safe_open(str(weights_file), "pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights_file}: cannot be read as safetensors ({exc})") from exc


def _canonical_names(policy: PI05Policy, header: dict[str, tuple[int, ...]]) -> dict[str, str]:
    """{name in the model: name in the file}, by lerobot's own key migration for older and openpi-converted
    pi0.5 checkpoints (one file key may feed two names: lm_head also fills embed_tokens), then its "model." prefix."""
    names: dict[str, str] = {}
    logging.disable(logging.WARNING)  # lerobot warns on every vision key
    try:
        for key, shape in header.items():
            fixed = policy._fix_pytorch_state_dict_keys({key: torch.empty(shape, device="meta")}, policy.config)  # noqa: SLF001
            names.update({k if k.startswith("model.") else f"model.{k}": key for k in fixed})
    finally:
        logging.disable(logging.NOTSET)
    return names


def verify_weights(policy: PI05Policy, weights_file: Path) -> dict[str, str]:
    """Check the file's tensor names and shapes against the (empty) model before anything is read.
    -> {canonical name in the model: name in the file}."""
    header = _weights_header(weights_file)
    file_name = _canonical_names(policy, header)
    shapes = {k: header[v] for k, v in file_name.items()}
    expected = policy.state_dict()
    mismatched = [f"{k}: checkpoint {shapes[k]} vs model {tuple(expected[k].shape)}"
                  for k in shapes if k in expected and shapes[k] != tuple(expected[k].shape)]
    if mismatched:
        raise CheckpointError(f"{weights_file}: {len(mismatched)} tensor(s) do not match the configured model, "
                              f"e.g. {mismatched[:3]}; were the model dimensions in config.json changed?")
    unexpected = [k for k in shapes if k not in expected]
    aliases = _tied_aliases(policy)
    missing = [k for k in expected if k not in shapes and not any(a in shapes for a in aliases.get(k, ()))]
    if missing or unexpected:
        raise CheckpointError(f"{weights_file}: {len(missing)} missing and {len(unexpected)} unexpected tensor(s), "
                              f"e.g. missing {missing[:3]}, unexpected {unexpected[:3]}")
    return file_name


def _tied_aliases(policy: PI05Policy) -> dict[str, list[str]]:
    """name -> the other names of the same parameter object (tied weights)."""
    groups: dict[int, list[str]] = {}
    for name, p in policy.named_parameters(remove_duplicate=False):
        groups.setdefault(id(p), []).append(name)
    return {n: [m for m in g if m != n] for g in groups.values() if len(g) > 1 for n in g}


def load_weights(policy: PI05Policy, weights_file: Path, file_name: dict[str, str]) -> None:
    """Assign the file's tensors into the empty model, one tensor at a time, each cast to the dtype lerobot
    gave that parameter (bfloat16 models keep the vision tower and norms in float32). `file_name`: what
    verify_weights returned for this model and file."""
    expected = policy.state_dict()
    state: dict[str, torch.Tensor] = {}
    try:
        with safe_open(str(weights_file), "pt") as f:
            for name, in_file in file_name.items():
                state[name] = f.get_tensor(in_file).to(expected[name].dtype)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{weights_file}: cannot be read as safetensors ({exc})") from exc
    policy.load_state_dict(state, strict=False, assign=True)
    del state
    for name, others in _tied_aliases(policy).items():  # assign replaced one name's Parameter: re-tie the rest
        loaded = policy.get_parameter(name)
        for other in others:
            module, _, leaf = other.rpartition(".")
            if policy.get_parameter(other).is_meta and not loaded.is_meta:
                policy.get_submodule(module)._parameters[leaf] = loaded  # noqa: SLF001
    empty = [n for n, t in [*policy.named_parameters(), *policy.named_buffers()] if t.is_meta]
    if empty:
        raise CheckpointError(f"{weights_file}: {len(empty)} tensor(s) were not loaded, e.g. {empty[:3]}")


def load_policy(path: str | Path | None = None, device: str | None = None, dtype: str | None = None,
                tokenizer: str | Path | None = None, stats: str | None = None,
                verified: VerifiedModel | None = None) -> LoadedPolicy:
    """Load and verify a pi0.5 checkpoint (a directory, a bundled name or a hub repo id; default: the bundled
    tiny checkpoint). `tokenizer`: a tokenizer directory that overrides the checkpoint's; `stats`: a LeRobotDataset
    (directory or hub id) whose statistics the normaliser steps use (stats_source.py); `verified`: the pre-serve
    check's model of this checkpoint in this dtype, filled instead of building and verifying another."""
    path = resolve_checkpoint(path)
    device = device or default_device()
    config = _read_config(path)
    config.device = device
    config.dtype = dtype or default_dtype(device)
    for name in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: {name} is missing")
    try:
        pre_stats, post_stats = stats_overrides(config, checked_stats(config, load_stats(stats), stats)) if stats \
            else ({}, {})
    except StatsError as exc:
        raise CheckpointError(str(exc)) from exc
    try:  # before the weights: a missing tokenizer should cost seconds, not the load of a 3 B model
        prompt_tokenizer, tokenizer_source = resolve_tokenizer(path, config, tokenizer)
    except TokenizerNotFound as exc:
        raise CheckpointError(str(exc)) from exc
    weights = path / "model.safetensors"
    if verified is None:
        verified = verified_empty_model(path, config)
    elif (verified.weights_file.resolve(), verified.dtype) != (weights.resolve(), str(config.dtype)):
        raise ValueError(f"the checked model is of {verified.weights_file} in {verified.dtype}, "
                         f"not of {weights} in {config.dtype}")
    policy = verified.policy
    n = sum(p.numel() for p in policy.parameters())
    size = f"{n / 1e9:.2f} B" if n >= 1e8 else f"{n / 1e6:.1f} M"  # the reach model is 1.2 M, pi0.5 4.14 B
    log.info("loading checkpoint %s (%s, %s parameters, %s on %s) ...", path, config.type, size, config.dtype,
             device)
    load_weights(policy, weights, verified.file_names)
    keep_rotary_float32(policy)  # lerobot's bfloat16 cast also cast the rotary frequency tables
    policy.to(device).eval()
    pre_overrides: dict[str, Any] = {"device_processor": {"device": device},
                                     tokenizer_step_name(path): {"tokenizer": prompt_tokenizer}, **pre_stats}
    preprocessor = PolicyProcessorPipeline.from_pretrained(path, config_filename=PREPROCESSOR_FILE,
                                                           overrides=pre_overrides)
    postprocessor = PolicyProcessorPipeline.from_pretrained(
        path, config_filename=POSTPROCESSOR_FILE, overrides=post_stats, to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action)
    ccr = policy.ccr_settings() if isinstance(policy, CofactPI05Policy) else None  # plain pi0.5: the engine's default
    return LoadedPolicy(policy, preprocessor, postprocessor, path, tokenizer_source, ccr)
