"""Real-time chunking (Black et al. 2025) for requests of a mixed batch, on lerobot's RTCProcessor.

A request may carry the actions of its previous chunk that the robot has not executed yet, the
inference delay d (how many of them will run before this chunk arrives) and the execution horizon s.
At every Euler step its velocity is pulled toward that prefix (weights 1 for the first d actions,
decaying to 0 at s), so the new chunk continues the old one at the seam.

lerobot's `RTCProcessor.denoise_step` takes one delay and one horizon for its whole batch, so the
adapter here groups a batch's RTC rows by (delay, horizon) and calls it once per group, on the
velocity the request would otherwise integrate (after OPG/CFG, see `RTCGuide`). Rows without RTC are
never touched, and a batch without RTC rows does no RTC work at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from cofact_client.rtc_inputs import InvalidRTC, RtcInputs

if TYPE_CHECKING:  # lerobot is imported where it is used: RtcInputs travels with every request's parameters
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor
    from lerobot.processor import PolicyProcessorPipeline


class ActionNormalizer:
    """The inverse of a checkpoint's postprocessor for actions: robot units -> the model's normalised space,
    with the postprocessor's own statistics, so normalise then unnormalise is the identity."""

    def __init__(self, postprocessor: PolicyProcessorPipeline, device: torch.device):
        from lerobot.processor import PolicyProcessorPipeline, UnnormalizerProcessorStep
        from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
        from lerobot.processor.normalize_processor import NormalizerProcessorStep

        steps = postprocessor.steps
        unnorm = next((s for s in steps if isinstance(s, UnnormalizerProcessorStep)), None)
        if unnorm is None:
            raise InvalidRTC("cofact.rtc: this checkpoint's postprocessor does not unnormalise actions")
        if any(getattr(s, "enabled", False) and type(s).__name__ == "AbsoluteActionsProcessorStep" for s in steps):
            # relative actions would need the state the chunk was computed from; not supported
            raise InvalidRTC("cofact.rtc: this checkpoint predicts actions relative to the state; RTC is not supported")
        self.pipeline = PolicyProcessorPipeline(
            steps=[NormalizerProcessorStep(features=unnorm.features, norm_map=unnorm.norm_map, stats=unnorm.stats,
                                           device=device)],
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action)

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        return self.pipeline(actions)


@dataclass
class RTCGroup:
    rows: torch.Tensor  # the loop rows (= request indices) of this group
    # [rows, chunk, padded action dims] normalised prefix actions, zero past each row's own and in the padded dims
    prefix: torch.Tensor
    delay: int
    horizon: int


@dataclass
class RTCGuide:
    """One batch's RTC work: applied to the velocity of its RTC rows at every Euler step."""

    processor: RTCProcessor
    groups: list[RTCGroup]
    action_dim: int

    def __call__(self, x: torch.Tensor, v: torch.Tensor, time: float) -> torch.Tensor:
        """v [R, L, A] with each RTC row replaced by lerobot's RTC-guided velocity; time runs from 1 (noise) to 0.

        Only the real action dims are guided: padded dims keep v, since they feed the next step's action_in_proj
        and the prefix has no values for them (as in guidance.guided_velocity)."""
        for g in self.groups:
            v_rows = v.index_select(0, g.rows)
            guided = self.processor.denoise_step(
                x_t=x.index_select(0, g.rows), prev_chunk_left_over=g.prefix, inference_delay=g.delay, time=time,
                original_denoise_step_partial=lambda _x, v_rows=v_rows: v_rows, execution_horizon=g.horizon)
            guided = torch.cat([guided[..., :self.action_dim], v_rows[..., self.action_dim:]], dim=-1)
            v = v.index_copy(0, g.rows, guided.to(v.dtype))
        return v


class RTCPlanner:
    """Builds a batch's RTCGuide on the host, once per batch: normalises each prefix and groups the rows."""

    def __init__(self, postprocessor: PolicyProcessorPipeline, action_dim: int, chunk_size: int,
                 device: torch.device, max_guidance_weight: float = 10.0, max_action_dim: int | None = None):
        from lerobot.policies.rtc.configuration_rtc import RTCConfig
        from lerobot.policies.rtc.modeling_rtc import RTCProcessor

        self.action_dim, self.chunk_size, self.device = action_dim, chunk_size, device
        # the loop's x_t has the model's padded action dims: a prefix that has them too is used as it is, where a
        # narrower one would be re-padded by lerobot (a tensor built on the CPU) at every group and Euler step
        self.padded_dim = max(action_dim, max_action_dim or action_dim)
        self._postprocessor = postprocessor
        self._normalizer: ActionNormalizer | None = None
        # lerobot's defaults (linear prefix weights, guidance clamp 10); delay and horizon come per request
        self.processor = RTCProcessor(RTCConfig(max_guidance_weight=max_guidance_weight))

    @property
    def normalizer(self) -> ActionNormalizer:
        if self._normalizer is None:  # built on first use: checkpoints that never see RTC need no support for it
            self._normalizer = ActionNormalizer(self._postprocessor, self.device)
        return self._normalizer

    def plan(self, rtc: Sequence[RtcInputs | None]) -> RTCGuide | None:
        """None when no request of the batch uses RTC."""
        users = [(i, r) for i, r in enumerate(rtc) if r is not None]
        if not users:
            return None
        # Alone, lerobot clamps a request's horizon to its prefix length and pads the prefix with zeros past it,
        # where the weights are 0; so rows with the same delay and clamped horizon share one call, exactly.
        by_schedule: dict[tuple[int, int], list[tuple[int, RtcInputs]]] = {}
        for i, r in users:
            r.check(self.action_dim, self.chunk_size)
            by_schedule.setdefault((r.delay, min(r.horizon, r.prefix_actions.shape[0])), []).append((i, r))
        groups = []
        for (delay, horizon), members in by_schedule.items():
            prefix = torch.zeros((len(members), self.chunk_size, self.padded_dim), dtype=torch.float32,
                                 device=self.device)
            for j, (_, r) in enumerate(members):
                actions = torch.as_tensor(r.prefix_actions, dtype=torch.float32, device=self.device)
                prefix[j, :actions.shape[0], :self.action_dim] = self.normalizer(actions[None])[0].float()
            rows = torch.tensor([i for i, _ in members], dtype=torch.long, device=self.device)
            groups.append(RTCGroup(rows, prefix, delay, horizon))
        return RTCGuide(self.processor, groups, self.action_dim)
