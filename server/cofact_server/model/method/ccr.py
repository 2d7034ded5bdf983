"""Feature-level intervention: Counterfactual Covariance Reduction (CCR).

Pure tensor code. Features are attention Keys or Values shaped [..., P, d] with a token
mask [..., P]; every leading dimension (sample, layer, K/V, kv-head) is a batch dimension,
so the whole eigen-solve for a batch is one call. Statistics are computed in float32.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch

from cofact_server.model.method.subspace import top_eigenpairs


@dataclass(frozen=True)
class Solver:
    """A symmetric eigensolver: `solve` [..., d, d] -> (eigenvalues ascending [..., d], eigenvectors [..., d, d]), or
    `top` (matrices, k) -> (the k largest eigenvalues descending, their eigenvectors [..., d, k], max |lambda|)."""

    name: str
    doc: str
    solve: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None
    top: Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] | None = None

    def top_k(self, delta: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(the k largest eigenvalues, descending [..., k]; their eigenvectors [..., d, k]; max |lambda| [..., 1])."""
        k = min(k, delta.shape[-1])
        if self.top is not None:
            return self.top(delta, k)
        evals, evecs = self.solve(delta)
        return evals[..., -k:].flip(-1), evecs[..., -k:].flip(-1), evals.abs().amax(-1, keepdim=True)


def eigh_on_cpu(delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """torch.linalg.eigh of the matrices copied to the CPU (LAPACK), the result copied back to their device."""
    evals, evecs = torch.linalg.eigh(delta.cpu())
    return evals.to(delta.device), evecs.to(delta.device)


def host_workers() -> int:
    """The cores this process may run on (its CPU affinity), for the threaded solve."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


_pools: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    if workers not in _pools:
        _pools[workers] = ThreadPoolExecutor(workers, thread_name_prefix="ccr-eigh")
    return _pools[workers]


def _pinned_copy(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """t on `device`; from or to CUDA through page-locked host memory, non-blocking (the caller syncs)."""
    if t.device == device:
        return t
    if device.type == "cpu":
        host = torch.empty(t.shape, dtype=t.dtype, pin_memory=True)
        return host.copy_(t, non_blocking=True)
    return (t if t.is_pinned() else t.pin_memory()).to(device, non_blocking=True)


def eigh_threaded(delta: torch.Tensor, workers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """torch.linalg.eigh on the host's cores: the batch split into one slice per worker thread (LAPACK releases the
    GIL), copied each way through pinned memory when the matrices are on CUDA. Exact: each matrix gets the same
    LAPACK call as in one serial eigh."""
    shape, d = delta.shape, delta.shape[-1]
    flat = delta.reshape(-1, d, d)
    host = _pinned_copy(flat, torch.device("cpu"))
    if flat.is_cuda:
        torch.cuda.current_stream(flat.device).synchronize()  # the copy must land before LAPACK reads it
    workers = max(1, min(len(host), workers or host_workers()))
    if workers == 1:
        evals, evecs = torch.linalg.eigh(host)
    else:
        parts = list(_pool(workers).map(torch.linalg.eigh, host.tensor_split(workers)))
        evals, evecs = torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    return (_pinned_copy(evals, delta.device).reshape(shape[:-1]),
            _pinned_copy(evecs, delta.device).reshape(shape))


# The one list of solvers (flags and checks derive from it). On CUDA, torch batches eigh only for matrices up to
# 32 x 32: at d = 256 it solves them one at a time and ends with a host sync, where the CPU's LAPACK takes the ~4
# matrices of a request (2 layers x K/V) after a ~1 MB copy each way; "eigh-threads" spreads that LAPACK work over
# the host's cores. The three are exact. "subspace" (subspace.py) is iterative: batched matmuls on the model's
# device; at its degree 12 x 24 rounds its kept subspace's projector is within 2e-5 of eigh's on K/V-shaped deltas
# (the 16th and 17th eigenvalues 6e-4 of the spectrum's width apart; fewer rounds left 0.06-0.3), at about 8x eigh's
# time on a CPU: its case is a GPU. Which is fastest there depends on the GPU and the host (bench/bench_ccr_solver.py,
# bench/gpu_check.sh). An earlier block-power "subspace" solver was removed: with no filter and a shift by a row-sum
# bound it kept too few directions, some with negative Rayleigh quotients, whenever the positive part of the spectrum
# is small beside the negative one, as in real K/V deltas.
SOLVERS: dict[str, Solver] = {
    "eigh": Solver("eigh", "torch.linalg.eigh on the model's device, exact and batched", solve=torch.linalg.eigh),
    "eigh-cpu": Solver("eigh-cpu", "torch.linalg.eigh on the CPU, a copy each way (for CUDA, whose eigh solves "
                       "matrices above 32 x 32 one at a time)", solve=eigh_on_cpu),
    "eigh-threads": Solver("eigh-threads", "torch.linalg.eigh on the CPU's cores, the batch split over one thread "
                           "per core, pinned non-blocking copies from and to CUDA", solve=eigh_threaded),
    "subspace": Solver("subspace", "Chebyshev-filtered subspace iteration for the top-k eigenpairs: batched matmuls "
                       "and 32 x 32 solves on the model's device, no host sync (for CUDA)", top=top_eigenpairs),
}
# Where in the backbone pass CCR acts (counterfactual.py). "forward": each chosen layer's factual K/V are cleaned as
# that layer computes them, before its attention uses them, so later layers and the cache see the cleaned states
# (the paper: "we intercept the computation of the Key and Value states"). "cache": the whole pass runs first, then
# the cached K/V of the chosen layers are cleaned in one batched solve. Identical when only the last layer is chosen.
PLACEMENTS = ("forward", "cache")
# "relative": lambda > eps * max|lambda| of the same matrix; "absolute": lambda > eps (the paper's wording).
EPS_MODES = ("relative", "absolute")
# Eigenvalues within this many float32 roundings (of max|lambda|) above the threshold cannot be told from it and are
# dropped, so a kept direction's Rayleigh quotient is never at or below the threshold.
ROUNDING_MARGIN = 64 * torch.finfo(torch.float32).eps


def masked_covariance(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Centred covariance over the valid tokens: [..., P, d], [..., P] -> [..., d, d] (float32)."""
    x = features.float()
    m = mask.to(torch.float32)[..., None]
    n = m.sum(dim=-2, keepdim=True)
    mean = (x * m).sum(dim=-2, keepdim=True) / n.clamp_min(1.0)
    xc = (x - mean) * m
    return xc.transpose(-1, -2) @ xc / (n - 1.0).clamp_min(1.0)


def bias_threshold(evals: torch.Tensor, eps: float, eps_mode: str) -> torch.Tensor:
    """The eigenvalue a bias direction must exceed, per matrix ([..., 1]); never below 0."""
    return threshold_for_radius(evals.abs().amax(-1, keepdim=True), eps, eps_mode)


def threshold_for_radius(radius: torch.Tensor, eps: float, eps_mode: str) -> torch.Tensor:
    """bias_threshold from max |lambda| ([..., 1])."""
    if eps_mode == "relative":
        threshold = eps * radius
    elif eps_mode == "absolute":
        threshold = torch.full_like(radius, float(eps))
    else:
        raise ValueError(f"unknown CCR eps mode {eps_mode!r}; expected one of {EPS_MODES}")
    return threshold.clamp_min(0.0) + ROUNDING_MARGIN * radius


def covariance_bias_basis(delta: torch.Tensor, top_k: int = 16, eps: float = 1e-3,
                          eps_mode: str = "relative", solver: str = "eigh") -> torch.Tensor:
    """U_bias [..., d, top_k]: the top_k eigenvectors of the symmetric delta [..., d, d] whose eigenvalue exceeds the
    threshold (bias_threshold), largest first; unused columns are zero, so one fixed-shape basis covers matrices with
    different numbers of bias directions. One batched torch.linalg.eigh call, no host synchronisation.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown CCR solver {solver!r}; expected one of {tuple(SOLVERS)}")
    vals, vecs, radius = SOLVERS[solver].top_k(delta.float(), top_k)
    keep = vals > threshold_for_radius(radius, eps, eps_mode)
    return vecs * keep[..., None, :].to(vecs.dtype)


def remove_bias(features: torch.Tensor, basis: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """F - beta (F U) U^T, computed in float32 and returned in the features' dtype.

    features [..., P, d], basis [..., d, k], beta broadcastable to the leading dims ([...]).
    """
    f = features.float()
    proj = (f @ basis) @ basis.transpose(-1, -2)
    return (f - beta.float()[..., None, None] * proj).to(features.dtype)


def counterfactual_bias_basis(
    factual: torch.Tensor, counterfactual: torch.Tensor, factual_mask: torch.Tensor,
    counterfactual_mask: torch.Tensor, top_k: int = 16, eps: float = 1e-3, eps_mode: str = "relative",
    solver: str = "eigh",
) -> torch.Tensor:
    """U_bias [S, G, d, k]: the positive eigenspace of Cov(cf) - Cov(f), per sample and group.

    factual/counterfactual: [S, G, P, d] (S samples, G groups = layers x K/V x kv-heads); masks [S, P].
    """
    sigma_f = masked_covariance(factual, factual_mask[:, None, :])
    sigma_cf = masked_covariance(counterfactual, counterfactual_mask[:, None, :])
    return covariance_bias_basis(sigma_cf - sigma_f, top_k=top_k, eps=eps, eps_mode=eps_mode, solver=solver)


def counterfactual_covariance_reduction(
    factual: torch.Tensor, counterfactual: torch.Tensor, factual_mask: torch.Tensor,
    counterfactual_mask: torch.Tensor, beta: torch.Tensor, top_k: int = 16, eps: float = 1e-3,
    eps_mode: str = "relative", solver: str = "eigh",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Clean factual features of the positive eigenspace of Cov(cf) - Cov(f); beta [S].

    Returns (cleaned factual features, basis [S, G, d, k]).
    """
    basis = counterfactual_bias_basis(factual, counterfactual, factual_mask, counterfactual_mask,
                                      top_k=top_k, eps=eps, eps_mode=eps_mode, solver=solver)
    return remove_bias(factual, basis, beta[:, None]), basis


# The paper's CCR footprint on pi0.5 (appendix table 5): layers 15 and 16 of an 18-layer backbone, and at most
# 16 bias directions of head_dim 256. Smaller models get the same relative footprint (see the defaults below).
PAPER_LAYERS, PAPER_DEPTH = (15, 16), 18
PAPER_TOP_K, PAPER_HEAD_DIM = 16, 256


@dataclass(frozen=True)
class CCRSettings:
    """Where and how CCR cleans: the backbone layers, at most top_k bias directions above eps, the placement and
    the eigensolver. Checked when made; a lerobot config, a server flag and the engine all build this one type."""

    layers: tuple[int, ...]
    top_k: int = PAPER_TOP_K
    eps: float = 1e-3
    # relative: lambda > eps * max|lambda| of the same delta, which does not depend on the K/V scale (that differs
    # between layers, between K and V, and between checkpoints); the paper gives no value for its absolute epsilon.
    eps_mode: str = "relative"
    placement: str = "forward"
    solver: str = "eigh"

    def __post_init__(self) -> None:
        if self.placement not in PLACEMENTS:
            raise ValueError(f"unknown CCR placement {self.placement!r}; expected one of {PLACEMENTS}")
        if self.eps_mode not in EPS_MODES:
            raise ValueError(f"unknown CCR eps mode {self.eps_mode!r}; expected one of {EPS_MODES}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown CCR solver {self.solver!r}; expected one of {tuple(SOLVERS)}")
        if self.top_k < 1:
            raise ValueError(f"CCR top_k must be >= 1, got {self.top_k}")
        if not self.eps >= 0:
            raise ValueError(f"CCR eps must be >= 0, got {self.eps}")

    def check_depth(self, depth: int) -> CCRSettings:
        bad = [layer for layer in self.layers if not 0 <= layer < depth]
        if bad:
            raise ValueError(f"CCR layers {bad} do not exist in a {depth}-layer backbone")
        return self

    def overridden(self, **values) -> CCRSettings:
        """These settings with the given fields replaced; None leaves a field as it is (an unset server flag)."""
        return dataclasses.replace(self, **{k: v for k, v in values.items() if v is not None})

    def describe(self) -> dict:
        """The applied settings, as the server's metadata reports them."""
        return {"layers": list(self.layers), "placement": self.placement, "top_k": self.top_k, "eps": self.eps,
                "eps_mode": self.eps_mode, "solver": self.solver}


def default_ccr_layers(depth: int) -> tuple[int, ...]:
    """The paper's layers 15 and 16 of 18, mapped linearly onto `depth` layers (l -> round(l (depth-1) / 17)).

    The same relative place in the network and about the same share of it: (15, 16) for pi0.5, only the
    last layer (3) of a 4-layer backbone, where "the last two" would be half the network.
    """
    return tuple(sorted({round(layer * (depth - 1) / (PAPER_DEPTH - 1)) for layer in PAPER_LAYERS}))


def default_ccr_top_k(head_dim: int) -> int:
    """The paper's 16 of 256 directions as a share of head_dim (1 at head_dim 16, where 16 would be all of them)."""
    return max(1, round(PAPER_TOP_K * head_dim / PAPER_HEAD_DIM))
