"""ServingPlan: what cofact-serve serves, resolved once where it starts (the checkpoint's directory, the key map and
the request schema it gives, the CCR settings, the engine options, the batching) and handed unchanged to the load,
the worker, the in-process batcher and every Ray replica; nothing below it works a setting out again."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from lerobot.utils.constants import ACTION, OBS_STATE

from cofact_server.model.checkpoints.check import CheckpointReport, inspect_checkpoint
from cofact_server.model.checkpoints.loading import VerifiedModel
from cofact_server.model.engine.counterfactual import backbone_depth, default_ccr_settings
from cofact_server.model.engine.options import EngineOptions
from cofact_server.model.lerobot_type.locate import CheckpointError
from cofact_server.model.lerobot_type.modeling_cofact_pi05 import CofactPI05Policy
from cofact_server.model.method.ccr import CCRSettings
from cofact_server.model.params import CofactParams
from cofact_server.serving.config import ServeConfig
from cofact_server.serving.schema import InputSpec


class PlanError(ValueError):
    """Settings that do not fit the checkpoint (a CCR layer it does not have); the message names the flag."""


@dataclass(frozen=True)
class ServingPlan:
    checkpoint: Path  # the local directory (a hub id or bundled name resolved, downloaded if need be)
    device: str
    dtype: str
    tokenizer: str | None
    stats: str | None
    threads: int | None
    key_map: tuple[tuple[str, str | None], ...]  # (wire key, feature), None for a camera left empty
    key_map_source: str  # where the key map comes from, in words
    spec: InputSpec  # what a request must carry: the key map onto the checkpoint's features
    ccr: CCRSettings  # the checkpoint's, the --ccr-* flags applied, checked against its depth
    engine: EngineOptions  # checked for the device, row buckets for max_batch
    defaults: CofactParams
    max_batch: int
    max_wait_s: float
    max_queue: int


def serving_device(cfg: ServeConfig) -> str:
    """--device, else cuda when available, else cpu."""
    return cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")


def plan_from_check(cfg: ServeConfig, report: CheckpointReport) -> ServingPlan:
    """The plan for `cfg` on the checkpoint `report` inspected (inspect_checkpoint with the device and dtype it is
    served in, so report.model is the model to load). Raises PlanError, EngineOptionError."""
    if report.model is None:
        raise ValueError("the report carries no model: inspect the checkpoint with its device")
    policy = report.model.policy
    config = policy.config
    o = cfg.ccr
    own = policy.ccr_settings() if isinstance(policy, CofactPI05Policy) else default_ccr_settings(policy.model)
    try:
        ccr = own.overridden(placement=o.placement, eps_mode=o.eps_mode, eps=o.eps, top_k=o.top_k, solver=o.solver,
                             layers=o.layers).check_depth(backbone_depth(policy.model))
    except ValueError as exc:
        raise PlanError(f"--ccr-layers: {exc}") from exc
    device = serving_device(cfg)
    spec = InputSpec.for_checkpoint(list(config.image_features), config.input_features[OBS_STATE].shape[0],
                                    report.key_map, config.output_features[ACTION].shape[0], config.chunk_size,
                                    tuple(config.image_resolution))
    return ServingPlan(
        checkpoint=report.path, device=device, dtype=report.model.dtype, tokenizer=cfg.tokenizer,
        stats=cfg.stats, threads=cfg.threads, key_map=tuple(report.key_map.items()),
        key_map_source=report.key_map_source, spec=spec, ccr=ccr,
        engine=cfg.engine.check_device(torch.device(device)).for_max_batch(cfg.max_batch), defaults=cfg.defaults,
        max_batch=cfg.max_batch, max_wait_s=cfg.max_wait_ms / 1e3, max_queue=cfg.limits.max_queue)


def resolve_plan(cfg: ServeConfig) -> tuple[ServingPlan, VerifiedModel]:
    """Check the checkpoint as --check does, in the device and dtype it is served in, and resolve the plan:
    -> (the plan, the model the check built and verified, for the load). Raises CheckpointError, KeyMapError,
    PlanError, EngineOptionError; a check's problems are a CheckpointError."""
    report = inspect_checkpoint(cfg.ckpt, cfg.key_map, cfg.tokenizer, device=serving_device(cfg), dtype=cfg.dtype,
                                stats=cfg.stats)
    if report.problems:
        raise CheckpointError(f"{report.path}: {'; '.join(report.problems)} (see --check)")
    return plan_from_check(cfg, report), report.model
