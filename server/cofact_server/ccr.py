"""Feature-level intervention: Counterfactual Covariance Reduction (CCR).

Pure tensor code. Features are attention Keys or Values shaped [..., P, d] with a token
mask [..., P]; every leading dimension (sample, layer, K/V, kv-head) is a batch dimension,
so the whole eigen-solve for a batch is one call. Statistics are computed in float32.
"""

from __future__ import annotations

import torch

SOLVERS = ("eigh", "subspace")


def masked_covariance(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Centred covariance over the valid tokens: [..., P, d], [..., P] -> [..., d, d] (float32)."""
    x = features.float()
    m = mask.to(torch.float32)[..., None]
    n = m.sum(dim=-2, keepdim=True)
    mean = (x * m).sum(dim=-2, keepdim=True) / n.clamp_min(1.0)
    xc = (x - mean) * m
    return xc.transpose(-1, -2) @ xc / (n - 1.0).clamp_min(1.0)


def _select_positive(evals_ascending: torch.Tensor, evecs: torch.Tensor, top_k: int,
                     eps: float, scale: torch.Tensor) -> torch.Tensor:
    """Keep the top_k eigenvectors whose eigenvalue exceeds eps * scale (and 0).

    Returns [..., d, top_k] with the unused columns zeroed, so one fixed-shape basis covers
    matrices with different numbers of bias directions.
    """
    k = min(top_k, evals_ascending.shape[-1])
    vals = evals_ascending[..., -k:].flip(-1)
    vecs = evecs[..., -k:].flip(-1)
    keep = (vals > eps * scale) & (vals > 0)
    return vecs * keep[..., None, :].to(vecs.dtype)


def covariance_bias_basis(delta: torch.Tensor, top_k: int = 16, eps: float = 1e-3,
                          solver: str = "eigh", iters: int = 24) -> torch.Tensor:
    """U_bias: orthonormal basis of the positive eigenspace of the symmetric delta [..., d, d].

    Eigenvalues count as positive above eps * max|lambda| (relative, so the threshold does not
    depend on the feature scale); at most top_k directions are kept, largest first.
    solver "eigh": batched torch.linalg.eigh (exact). "subspace": batched block power iteration
    on delta + s*I, then Rayleigh-Ritz on the small k x k problem: only matmuls, a batched QR and
    a k x k eigh, which avoids the per-matrix loop CUDA's eigh runs for matrices above 32 x 32.
    """
    delta = delta.float()
    if solver == "eigh":
        evals, evecs = torch.linalg.eigh(delta)
        return _select_positive(evals, evecs, top_k, eps, evals.abs().amax(-1, keepdim=True))
    if solver != "subspace":
        raise ValueError(f"unknown CCR solver {solver!r}; expected one of {SOLVERS}")
    d = delta.shape[-1]
    k = min(top_k, d)
    block = min(d, k + max(4, k // 2))  # oversampling speeds convergence to lambda_k / lambda_(block+1)
    gen = torch.Generator(device="cpu").manual_seed(0)
    radius = _spectral_radius(delta, gen)
    # Shifting by the spectral radius maps every eigenvalue to [0, 2 rho] in order, so the dominant
    # subspace of the shifted matrix is the most positive one of delta.
    shifted = delta + radius[..., None] * torch.eye(d, dtype=delta.dtype, device=delta.device)
    start = torch.randn(d, block, generator=gen, dtype=delta.dtype).to(delta.device)
    q = start.expand(*delta.shape[:-2], d, block)
    for _ in range(iters):
        q = torch.linalg.qr(shifted @ q).Q
    ritz_vals, ritz_vecs = torch.linalg.eigh(q.transpose(-1, -2) @ delta @ q)
    return _select_positive(ritz_vals, q @ ritz_vecs, k, eps, radius)


def _spectral_radius(delta: torch.Tensor, gen: torch.Generator, iters: int = 12) -> torch.Tensor:
    """Power-iteration estimate of max|lambda| per matrix ([..., 1])."""
    x = torch.randn(delta.shape[-1], 1, generator=gen, dtype=delta.dtype).to(delta.device)
    x = x.expand(*delta.shape[:-2], -1, 1)
    for _ in range(iters):
        x = delta @ x
        x = x / x.norm(dim=-2, keepdim=True).clamp_min(1e-30)
    return (delta @ x).norm(dim=-2)


def remove_bias(features: torch.Tensor, basis: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """F - beta (F U) U^T, computed in float32 and returned in the features' dtype.

    features [..., P, d], basis [..., d, k], beta broadcastable to the leading dims ([...]).
    """
    f = features.float()
    proj = (f @ basis) @ basis.transpose(-1, -2)
    return (f - beta.float()[..., None, None] * proj).to(features.dtype)


def counterfactual_bias_basis(
    factual: torch.Tensor, counterfactual: torch.Tensor, factual_mask: torch.Tensor,
    counterfactual_mask: torch.Tensor, top_k: int = 16, eps: float = 1e-3, solver: str = "eigh",
) -> torch.Tensor:
    """U_bias [S, G, d, k]: the positive eigenspace of Cov(cf) - Cov(f), per sample and group.

    factual/counterfactual: [S, G, P, d] (S samples, G groups = layers x K/V x kv-heads); masks [S, P].
    """
    sigma_f = masked_covariance(factual, factual_mask[:, None, :])
    sigma_cf = masked_covariance(counterfactual, counterfactual_mask[:, None, :])
    return covariance_bias_basis(sigma_cf - sigma_f, top_k=top_k, eps=eps, solver=solver)


def counterfactual_covariance_reduction(
    factual: torch.Tensor, counterfactual: torch.Tensor, factual_mask: torch.Tensor,
    counterfactual_mask: torch.Tensor, beta: torch.Tensor, top_k: int = 16, eps: float = 1e-3,
    solver: str = "eigh",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Clean factual features of the positive eigenspace of Cov(cf) - Cov(f); beta [S].

    Returns (cleaned factual features, basis [S, G, d, k]).
    """
    basis = counterfactual_bias_basis(factual, counterfactual, factual_mask, counterfactual_mask,
                                      top_k=top_k, eps=eps, solver=solver)
    return remove_bias(factual, basis, beta[:, None]), basis
