"""The top-k algebraic eigenpairs of a batch of symmetric matrices by Chebyshev-filtered subspace iteration.

Pure tensor code, fixed work (no data-dependent control flow, no host sync): a few Lanczos steps bound the spectrum
from below; a block of k + 16 vectors is then filtered by a Chebyshev polynomial that grows above the block's lowest
Ritz value and stays within [-1, 1] on the rest of the spectrum, re-orthonormalised (QR) and Rayleigh-Ritz
projected, round after round. Everything is batched matmuls, QRs of d x block matrices and symmetric eigen-solves of
block x block ones (32 x 32 for k = 16, the size CUDA's eigh still batches): its case is a GPU, where torch's eigh of
256 x 256 matrices runs one matrix at a time. On a CPU LAPACK's full eigh is faster.
"""

from __future__ import annotations

import torch

EXTRA_VECTORS = 16  # block = top_k + this: the Ritz vectors past top_k guard the convergence of the last kept ones
LANCZOS_STEPS = 12
# Degree and rounds: on K/V-shaped 256 x 256 deltas (a positive part of 10 * 0.79^i beside a negative bulk to -100,
# so the 16th and 17th eigenvalues are 0.06 apart in a spectrum 110 wide) 12 matrix products a round x 24 rounds
# brought the kept subspace's projector within 1.4e-4 of eigh's (16 x 16: 6e-4; 24 x 12: 1e-3; 8 x 8: 0.34). A
# degree-12 polynomial grows the top of a well-separated spectrum up to 1e12 times past the rest: each step
# rescales the columns (no overflow) and Householder QR, not the Gram matrix, re-orthonormalises the block.
DEGREE, ROUNDS = 12, 24


def lanczos_bounds(a: torch.Tensor, steps: int = LANCZOS_STEPS, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(a lower bound of each matrix's spectrum, an estimate of its most negative eigenvalue), both [..., 1]: the
    smallest Ritz value of `steps` Lanczos steps, minus the last residual norm for the bound."""
    gen = torch.Generator(device=a.device).manual_seed(seed)
    q = torch.randn((*a.shape[:-1], 1), generator=gen, device=a.device, dtype=a.dtype)
    q = q / torch.linalg.vector_norm(q, dim=-2, keepdim=True)
    q_prev, beta = torch.zeros_like(q), torch.zeros_like(q[..., :1, :])
    alphas, betas = [], []
    for _ in range(steps):
        w = a @ q - beta * q_prev
        alpha = (q * w).sum(-2, keepdim=True)
        w = w - alpha * q
        q_prev, beta = q, torch.linalg.vector_norm(w, dim=-2, keepdim=True)
        q = w / beta.clamp_min(torch.finfo(a.dtype).tiny)
        alphas.append(alpha[..., 0, 0])
        betas.append(beta[..., 0, 0])
    off = torch.stack(betas[:-1], -1)
    tridiagonal = torch.diag_embed(torch.stack(alphas, -1)) + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
    lowest = torch.linalg.eigvalsh(tridiagonal)[..., :1]
    return lowest - betas[-1][..., None], lowest


def orthonormalised(y: torch.Tensor) -> torch.Tensor:
    """Orthonormal columns spanning y's (Householder QR)."""
    return torch.linalg.qr(y).Q


def rayleigh_ritz(a: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ritz values (descending) and vectors of `a` in span(x), x with orthonormal columns."""
    h = x.transpose(-1, -2) @ a @ x
    theta, w = torch.linalg.eigh((h + h.transpose(-1, -2)) / 2)
    return theta.flip(-1), (x @ w).flip(-1)


def chebyshev_filter(a: torch.Tensor, x: torch.Tensor, degree: int, low: torch.Tensor,
                     cut: torch.Tensor) -> torch.Tensor:
    """T_degree((a - c) / e) x, with [low, cut] mapped onto [-1, 1]: eigenvalues above `cut` grow, the rest stay
    within 1 ([..., 1] bounds per matrix)."""
    e = ((cut - low) / 2).clamp_min(torch.finfo(a.dtype).tiny)[..., None]
    c = ((cut + low) / 2)[..., None]
    previous, current = x, (a @ x - c * x) / e
    for _ in range(degree - 1):
        previous, current = current, 2 * (a @ current - c * current) / e - previous
        scale = torch.linalg.vector_norm(current, dim=-2, keepdim=True).clamp_min(torch.finfo(a.dtype).tiny)
        previous, current = previous / scale, current / scale  # the same per column: the span is unchanged
    return current


def top_eigenpairs(a: torch.Tensor, k: int, degree: int = DEGREE, rounds: int = ROUNDS,
                   seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(the k largest eigenvalues, descending [..., k]; their eigenvectors [..., d, k]; an estimate of max |lambda|
    [..., 1]) of symmetric a [..., d, d]. A block as wide as the matrix gets the exact eigh instead."""
    d = a.shape[-1]
    block = min(d, k + EXTRA_VECTORS)
    if block >= d:
        evals, evecs = torch.linalg.eigh(a)
        return evals[..., -k:].flip(-1), evecs[..., -k:].flip(-1), evals.abs().amax(-1, keepdim=True)
    low, most_negative = lanczos_bounds(a)
    gen = torch.Generator(device=a.device).manual_seed(seed)
    x = orthonormalised(torch.randn((*a.shape[:-1], block), generator=gen, device=a.device, dtype=a.dtype))
    theta, x = rayleigh_ritz(a, x)
    for _ in range(rounds):
        # the block's lowest Ritz value is at most its block-th eigenvalue (interlacing): the wanted ones lie above
        x = orthonormalised(chebyshev_filter(a, x, degree, low, theta[..., -1:]))
        theta, x = rayleigh_ritz(a, x)
    radius = torch.maximum(most_negative.abs(), theta[..., :1].abs())
    return theta[..., :k], x[..., :k], radius
