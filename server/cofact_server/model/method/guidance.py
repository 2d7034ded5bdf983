"""Action-level interventions: combine factual and counterfactual velocities per sample.

Pure tensor code, no model knowledge. Velocities are [N, H, D_pad]; only the first
`action_dim` dimensions are real (pi0.5 pads actions to 32), the rest never enter a statistic.
Every combination below is written as v_cond + gamma * direction, except CFG, so that
gamma = 0 returns the factual velocity for opg/add/sub (and gamma = 1 does for cfg).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

Combine = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, int, float], torch.Tensor]


@dataclass(frozen=True)
class GuidanceMode:
    """One action-level mode: its wire name, its code inside a batch, and how it combines velocities."""

    name: str
    code: int
    doc: str
    combine: Combine | None  # (v_cond, v_uncond, gamma [N], action_dim, eps) -> velocity; None: v_cond as is


# The one list of modes: the server's flags, its metadata and the request checks are derived from it.
GUIDANCE_MODES: dict[str, GuidanceMode] = {}


def register_mode(name: str, doc: str) -> Callable[[Combine | None], Combine | None]:
    def add(combine: Combine | None) -> Combine | None:
        if name in GUIDANCE_MODES:
            raise ValueError(f"guidance mode {name!r} is registered twice")
        GUIDANCE_MODES[name] = GuidanceMode(name, len(GUIDANCE_MODES), doc, combine)
        return combine
    return add


register_mode("none", "plain pi0.5: the factual velocity")(None)

# Below this squared norm (per element of the real action block) v_uncond carries no
# direction: projecting onto it would divide noise by noise, so v_proj is taken as zero.
DEGENERATE_SQNORM = 1e-12


def _flat_real(v: torch.Tensor, action_dim: int) -> torch.Tensor:
    return v[..., :action_dim].reshape(v.shape[0], -1)


def orthogonal_component(v_cond: torch.Tensor, v_uncond: torch.Tensor, action_dim: int,
                         eps: float = 1e-6) -> torch.Tensor:
    """v_perp = v_cond - <v_cond, v_uncond> / (||v_uncond||^2 + eps) * v_uncond, per sample.

    Inner products run over horizon x real action dims in float32. Padded dims of the
    result are zero. When ||v_uncond|| is ~0 the projection is defined as zero (v_perp = v_cond).
    """
    c = _flat_real(v_cond, action_dim).float()
    u = _flat_real(v_uncond, action_dim).float()
    sq = (u * u).sum(dim=1)
    coef = (c * u).sum(dim=1) / (sq + eps)
    degenerate = sq <= DEGENERATE_SQNORM * u.shape[1]
    coef = torch.where(degenerate, torch.zeros_like(coef), coef)
    perp = c - coef[:, None] * u
    out = torch.zeros_like(v_cond, dtype=torch.float32)
    out[..., :action_dim] = perp.reshape(v_cond.shape[0], v_cond.shape[1], action_dim)
    return out


@register_mode("opg", "Orthogonal Projection Guidance (the paper's): v_cond + gamma * (v_cond orthogonal to v_uncond)")
def _opg(v_cond, v_uncond, gamma, action_dim, eps):
    return opg_velocity(v_cond, v_uncond, gamma, action_dim, eps)


def opg_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, gamma: torch.Tensor,
                 action_dim: int, eps: float = 1e-6) -> torch.Tensor:
    """Orthogonal Projection Guidance: v_cond + gamma * v_perp (gamma is [N])."""
    perp = orthogonal_component(v_cond, v_uncond, action_dim, eps)
    return (v_cond.float() + gamma.float()[:, None, None] * perp).to(v_cond.dtype)


@register_mode("cfg", "classifier-free style extrapolation: v_uncond + gamma (v_cond - v_uncond)")
def _cfg(v_cond, v_uncond, gamma, action_dim, eps):
    return cfg_velocity(v_cond, v_uncond, gamma)


def cfg_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """Scalar extrapolation (the paper's CAG/CFG baseline): v_uncond + gamma (v_cond - v_uncond)."""
    g = gamma.float()[:, None, None]
    return (v_uncond.float() + g * (v_cond.float() - v_uncond.float())).to(v_cond.dtype)


@register_mode("add", "table 3's Add baseline: v_cond + gamma * v_uncond")
def _add(v_cond, v_uncond, gamma, action_dim, eps):
    return add_velocity(v_cond, v_uncond, gamma)


def add_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """Table-3 'Add' baseline: v_cond + gamma * v_uncond (amplifies the visual prior)."""
    return (v_cond.float() + gamma.float()[:, None, None] * v_uncond.float()).to(v_cond.dtype)


@register_mode("sub", "table 3's Sub baseline: v_cond - gamma * v_uncond")
def _sub(v_cond, v_uncond, gamma, action_dim, eps):
    return sub_velocity(v_cond, v_uncond, gamma)


def sub_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """Table-3 'Sub' baseline: v_cond - gamma * v_uncond (removes the whole prior, collinear part included)."""
    return (v_cond.float() - gamma.float()[:, None, None] * v_uncond.float()).to(v_cond.dtype)


def guided_velocity(v_cond: torch.Tensor, v_uncond: torch.Tensor, mode: torch.Tensor,
                    gamma: torch.Tensor, action_dim: int, eps: float = 1e-6) -> torch.Tensor:
    """Per-sample dispatch over a mixed batch; mode is an int tensor [N] of GuidanceMode codes.

    Each sample's result depends only on its own rows, so a request's output is the same
    whichever requests share its batch. Every mode is computed for every row and picked with
    torch.where: no data-dependent shapes, no host sync, the same kernels at every step.
    Padded action dims keep v_cond's values in every mode: they feed action_in_proj at the next
    Euler step, so changing them would change the real dims.
    """
    real = v_cond[..., :action_dim]
    out = real
    for m in GUIDANCE_MODES.values():
        if m.combine is not None:
            chosen = (mode == m.code)[:, None, None]
            combined = m.combine(v_cond, v_uncond, gamma, action_dim, eps)[..., :action_dim]
            out = torch.where(chosen, combined.to(real.dtype), out)
    return torch.cat([out, v_cond[..., action_dim:]], dim=-1)


MODE_NONE, MODE_OPG, MODE_CFG, MODE_ADD, MODE_SUB = (GUIDANCE_MODES[n].code
                                                     for n in ("none", "opg", "cfg", "add", "sub"))
