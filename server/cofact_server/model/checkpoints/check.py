"""`cofact-serve --ckpt X --check`: what a checkpoint expects and how requests will feed it, without
building the model's weights or starting any server.

The same inspection runs before `cofact-serve` starts its servers, so whatever --check reports as a
problem is also a one-line start-up error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors import SafetensorError, safe_open

from cofact_server.model.checkpoints import key_maps
from cofact_server.model.checkpoints.loading import (
    PREPROCESSOR_FILE,
    CheckpointError,
    VerifiedModel,
    _read_config,
    default_dtype,
    resolve_checkpoint,
    verified_empty_model,
)
from cofact_server.model.checkpoints.prompt_tokenizer import TokenizerNotFound, resolve_tokenizer, tokenizer_step_name
from cofact_server.model.checkpoints.stats_source import (
    REQUIRED_STATS,
    STATS_FILE,
    StatsError,
    checked_stats,
    load_stats,
    stats_overrides,
)
from cofact_server.model.lerobot_type.configuration_cofact_pi05 import CofactPI05Config


@dataclass
class CheckpointReport:
    path: Path
    key_map: dict[str, str | None]
    key_map_source: str = ""  # where the key map comes from, in words
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    model: VerifiedModel | None = None  # the model built for the check, for the load that follows it

    def text(self) -> str:
        verdict = "ok" if not self.problems else "\n".join(f"problem: {p}" for p in self.problems)
        return "\n".join([*self.lines, verdict])


def effective_key_map(parsed: dict[str, str | None] | None, config, image_features: list[str]
                      ) -> tuple[dict[str, str | None], str]:
    """The key map a server uses, and where it comes from: --key-map, the checkpoint's wire_keys, a preset
    matching its cameras, or openpi's LIBERO keys by position."""
    if parsed is not None:
        return parsed, "--key-map"
    if isinstance(config, CofactPI05Config) and config.wire_keys:
        return dict(config.wire_keys), "the checkpoint's wire_keys"
    preset = key_maps.preset_for(image_features)
    if preset is not None:
        return dict(key_maps.PRESETS[preset]), f"preset {preset} (matches the checkpoint's cameras)"
    return key_maps.default_key_map(image_features), "openpi's LIBERO keys onto the cameras in order"


def inspect_checkpoint(ckpt: str | None, key_map: str | None = None, tokenizer: str | None = None,
                       device: str | None = None, dtype: str | None = None, stats: str | None = None
                       ) -> CheckpointReport:
    """Raises CheckpointError / KeyMapError for what makes the checkpoint unusable; other findings are problems.
    Given the device and dtype it will be served in, report.model is the model the load fills (load_policy's
    `verified`)."""
    path = resolve_checkpoint(ckpt)
    config = _read_config(path)
    if device is not None:
        config.dtype = dtype or default_dtype(device)
    image_features = list(config.image_features)
    mapping, source = effective_key_map(key_maps.parse_key_map(key_map), config, image_features)
    images, empty, (state_wire, _) = key_maps.split_key_map(mapping, image_features)
    report = CheckpointReport(path, mapping, source)
    add = report.lines.append
    add(f"checkpoint: {path}" + (f" (from {ckpt})" if ckpt and str(path) != ckpt else ""))
    try:  # before the weights, as load_policy does
        tok, tok_source = resolve_tokenizer(path, config, tokenizer)
    except TokenizerNotFound as exc:
        raise CheckpointError(str(exc)) from exc
    overrides: dict = {}
    if stats:  # before the model is built, as the tokenizer
        try:
            overrides = stats_overrides(config, checked_stats(config, load_stats(stats), stats))[0]
        except StatsError as exc:
            raise CheckpointError(str(exc)) from exc
    tokenizer_line = (f"tokenizer: {type(tok).__name__} from {tok_source} "
                      f"(prompts up to {config.tokenizer_max_length} tokens)")
    report.model = verified_empty_model(path, config)
    policy, n_tensors = report.model.policy, len(report.model.file_names)
    used = sum(p.numel() for n, p in policy.named_parameters() if "lm_head" not in n)
    size = f"{used / 1e9:.2f} B" if used >= 1e8 else f"{used / 1e6:.2f} M"
    add(f"policy type: {config.type} ({size} parameters used at inference; model.safetensors: "
        f"{n_tensors} tensors, names and shapes match the model)")
    res = config.image_resolution
    add(f"cameras (resized with padding to {res[0]}x{res[1]}); key map: {source}")
    wire_of = {f: w for w, f in images.items()}
    for feature in image_features:
        shape = "x".join(map(str, config.image_features[feature].shape))
        add(f"  {feature} [{shape}] <- " + (wire_of[feature] if feature in wire_of else "empty, masked"))
    state_dim = config.input_features[OBS_STATE].shape[0]
    action_dim = config.output_features[ACTION].shape[0]
    add(f"state: {OBS_STATE} [{state_dim}] <- {state_wire} (normalised, discretised into 256 bins in the prompt)")
    add(f"actions: [{config.chunk_size}, {action_dim}] per request (padded to {config.max_action_dim})")
    add(tokenizer_line)
    _check_statistics(path, config, tok, report, overrides, stats)
    if empty:
        add(f"empty cameras: {', '.join(empty)} (fed and masked as lerobot's pi0.5 does for a missing camera)")
    return report


def _readable(safetensors_file: Path) -> bool:
    try:
        with safe_open(safetensors_file, "pt") as f:
            for name in f.keys():
                f.get_tensor(name)
    except (SafetensorError, OSError):
        return False
    return True


def _check_statistics(path: Path, config, tok, report: CheckpointReport, overrides: dict | None = None,
                      stats: str | None = None) -> None:
    try:
        pre = PolicyProcessorPipeline.from_pretrained(path, config_filename=PREPROCESSOR_FILE,
                                                      overrides={tokenizer_step_name(path): {"tokenizer": tok},
                                                                 **(overrides or {})})
    except SafetensorError as exc:  # a statistics file cut short (a crash mid-write, a partial copy)
        torn = [f.name for f in sorted(path.glob("policy_preprocessor_*.safetensors")) if not _readable(f)]
        raise CheckpointError(f"{path}/{', '.join(torn) or PREPROCESSOR_FILE}: cannot be read "
                              f"({' '.join(str(exc).split())}); copy the checkpoint again") from exc
    except (OSError, ValueError, KeyError) as exc:
        report.problems.append(f"{PREPROCESSOR_FILE} cannot be loaded ({' '.join(str(exc).split())})")
        return
    normalizers = [s for s in pre.steps if isinstance(s, NormalizerProcessorStep)]
    if not normalizers:
        report.problems.append(f"{PREPROCESSOR_FILE} has no normalizer step: states would reach the model unnormalised")
        return
    step = normalizers[0]
    found = []
    for feature, kind in ((OBS_STATE, "STATE"), (ACTION, "ACTION")):
        mode = str(getattr(config.normalization_mapping.get(kind), "value", config.normalization_mapping.get(kind)))
        need = REQUIRED_STATS.get(mode, ())
        have = set((step.stats or {}).get(feature, {}))
        missing = [k for k in need if k not in have]
        if missing:
            report.problems.append(f"normalisation statistics for {feature} ({mode}) lack {missing}: pass --stats "
                                   f"DATASET (a LeRobotDataset directory or hub dataset id whose {STATS_FILE} has "
                                   f"{feature}, e.g. the dataset the checkpoint is fine-tuned on)")
        found.append(f"{feature} {mode} {'/'.join(need) or '-'}")
    report.lines.append(f"normalisation statistics: {'; '.join(found)}"
                        + ((f" (from --stats {stats})" if stats else " (present)") if not report.problems else ""))
