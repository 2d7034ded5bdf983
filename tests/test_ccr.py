"""Feature-level intervention (CCR) on random tensors."""

import pytest
import torch

from cofact_server.model.method import ccr


def features(s=3, g=4, p=40, d=16, seed=0):
    gen = torch.Generator().manual_seed(seed)
    f = torch.randn(s, g, p, d, generator=gen)
    # the counterfactual branch carries extra variance along a few directions
    bias_dirs = torch.linalg.qr(torch.randn(d, 3, generator=gen)).Q
    cf = f + 3.0 * torch.randn(s, g, p, 3, generator=gen) @ bias_dirs.T
    mask = torch.ones(s, p, dtype=torch.bool)
    mask[1, 30:] = False
    return f, cf, mask, bias_dirs


def test_masked_covariance_matches_torch_cov_on_valid_tokens():
    f, _, mask, _ = features()
    cov = ccr.masked_covariance(f, mask[:, None, :])
    for s in range(f.shape[0]):
        valid = f[s, 0][mask[s]]
        torch.testing.assert_close(cov[s, 0], torch.cov(valid.T), atol=1e-5, rtol=1e-5)


def test_eigh_basis_is_the_positive_eigenspace():
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(5, 12, 12, generator=gen)
    delta = a + a.transpose(-1, -2)
    basis = ccr.covariance_bias_basis(delta, top_k=12, eps=1e-3)
    for i in range(5):
        vals, vecs = torch.linalg.eigh(delta[i])
        pos = vecs[:, vals > 1e-3 * vals.abs().max()]
        proj_ref = pos @ pos.T
        proj = basis[i] @ basis[i].T
        torch.testing.assert_close(proj, proj_ref, atol=1e-5, rtol=1e-5)


def test_top_k_caps_the_basis_to_the_largest_eigenvalues():
    delta = torch.diag(torch.tensor([5.0, 4.0, 3.0, -1.0, 0.0, 2.0]))
    basis = ccr.covariance_bias_basis(delta, top_k=2)
    kept = (basis.abs().sum(0) > 0).sum()
    assert kept == 2
    proj = basis @ basis.T
    torch.testing.assert_close(torch.diag(proj), torch.tensor([1.0, 1.0, 0, 0, 0, 0]))


def test_no_positive_eigenvalue_gives_an_empty_basis():
    delta = -torch.eye(8)
    assert ccr.covariance_bias_basis(delta).abs().max() == 0


def test_beta_one_makes_features_orthogonal_to_the_basis():
    f, cf, mask, _ = features()
    clean, basis = ccr.counterfactual_covariance_reduction(f, cf, mask, mask, torch.ones(3), top_k=4)
    assert (clean @ basis).abs().max() < 1e-4


def test_beta_zero_leaves_features_untouched():
    f, cf, mask, _ = features()
    clean, _ = ccr.counterfactual_covariance_reduction(f, cf, mask, mask, torch.zeros(3))
    assert torch.equal(clean, f)


def test_basis_finds_the_counterfactual_bias_directions():
    f, cf, mask, bias_dirs = features(p=400)
    _, basis = ccr.counterfactual_covariance_reduction(f, cf, mask, mask, torch.ones(3), top_k=3)
    # the recovered 3-dim subspace is the planted one
    overlap = torch.linalg.matrix_norm(bias_dirs.T @ basis, ord="fro") ** 2
    assert (overlap > 2.75).all()  # of at most 3; sample 1 has only 30 valid tokens


def test_batched_equals_per_sample_loop():
    f, cf, mask, _ = features()
    beta = torch.tensor([0.15, 1.0, 0.5])
    clean, _ = ccr.counterfactual_covariance_reduction(f, cf, mask, mask, beta)
    for s in range(3):
        one, _ = ccr.counterfactual_covariance_reduction(f[s:s + 1], cf[s:s + 1], mask[s:s + 1], mask[s:s + 1],
                                                         beta[s:s + 1])
        torch.testing.assert_close(clean[s:s + 1], one, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------ the solver at pi0.5's head_dim
D = 256


def spectrum(name: str, n: int = 6) -> torch.Tensor:
    """[n, D] eigenvalues (float64). planted: 16 clear bias directions over a small-noise bulk; clustered: 4 groups of
    4 nearly equal eigenvalues beside large negative ones; kv: shaped like real K/V deltas, lambda_max / |lambda_min|
    about 0.1 with a slowly decaying positive part, so the top_k = 16 cap cuts through it."""
    gen = torch.Generator().manual_seed(1)
    uniform = torch.rand(n, D, generator=gen, dtype=torch.float64)
    if name == "planted":
        return torch.cat([torch.linspace(10, 5, 16, dtype=torch.float64).expand(n, 16), uniform[:, 16:] * 3.5 - 3], 1)
    if name == "clustered":
        groups = torch.tensor([8.0, 6.0, 4.0, 2.0], dtype=torch.float64).repeat_interleave(4)
        return torch.cat([groups * (1 + 1e-6 * uniform[:, :16]), 0.3 - 20 * uniform[:, 16:]], 1)
    positive = 10 * 0.79 ** torch.arange(30, dtype=torch.float64)
    return torch.cat([positive.expand(n, 30), -100 * uniform[:, 30:] ** 2], 1)


def symmetric(eigenvalues: torch.Tensor, seed: int = 2) -> torch.Tensor:
    """A float32 symmetric matrix per row of eigenvalues, with random eigenvectors."""
    gen = torch.Generator().manual_seed(seed)
    q = torch.linalg.qr(torch.randn(eigenvalues.shape[0], D, D, generator=gen, dtype=torch.float64)).Q
    return (q @ torch.diag_embed(eigenvalues) @ q.transpose(-1, -2)).float()


def largest_principal_angle_sine(basis: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """sin of the largest principal angle between span(basis) and span(reference), per matrix (float64)."""
    residual = basis - reference @ (reference.transpose(-1, -2) @ basis)
    return torch.linalg.matrix_norm(residual, ord=2)


# The accuracy table (observed on this CPU, float32 eigh against float64 eigh of the same matrices):
#   spectrum   top_k  sin(largest principal angle)
#   planted    16 / 8    7e-7 / 3e-6
#   clustered  16 / 8    3e-6 / 2e-6
#   kv         16 / 8    8e-5 / 2e-5   (float32 round-off over a gap of 0.06 beside |lambda| = 100)
@pytest.mark.parametrize("solver", list(ccr.SOLVERS))
@pytest.mark.parametrize("top_k", [16, 8])
@pytest.mark.parametrize("name", ["planted", "clustered", "kv"])
def test_bias_basis_matches_float64_eigh_at_head_dim_256(name, top_k, solver):
    delta = symmetric(spectrum(name))
    basis = ccr.covariance_bias_basis(delta, top_k=top_k, solver=solver).double()
    kept = (basis.abs().sum(-2) > 0).sum(-1)
    assert (kept == top_k).all()  # every spectrum has more than top_k directions above the threshold
    reference = torch.linalg.eigh(delta.double()).eigenvectors[..., -top_k:]
    assert largest_principal_angle_sine(basis, reference).max() < 1e-4
    # orthonormal columns, largest eigenvalue first
    torch.testing.assert_close(basis.transpose(-1, -2) @ basis, torch.eye(top_k, dtype=torch.float64).expand(
        delta.shape[0], -1, -1), atol=1e-5, rtol=0)
    rayleigh = torch.einsum("nik,nij,njk->nk", basis, delta.double(), basis)
    assert (rayleigh[:, :-1] >= rayleigh[:, 1:] - 1e-4).all()  # ties within a cluster come in any order


@pytest.mark.parametrize("eps_mode, eps", [("relative", 1e-3), ("absolute", 0.01), ("absolute", 0.0)])
def test_no_kept_direction_is_at_or_below_the_threshold(eps_mode, eps):
    threshold = 0.01 if eps > 0 else 0.0  # relative: 1e-3 * max|lambda| = 1e-3 * 10
    at_and_around = torch.tensor([threshold + 1e-3, threshold, threshold - 1e-6, threshold - 1e-3])
    values = spectrum("planted", 4)
    values[:, 8:12] = at_and_around  # 8 clear directions, then one just above the threshold, then at and below
    values[:, 12:] = -values[:, 12:].abs() - 0.01  # a bulk well below it
    delta = symmetric(values)
    basis = ccr.covariance_bias_basis(delta, top_k=16, eps=eps, eps_mode=eps_mode).double()
    rayleigh = torch.einsum("nik,nij,njk->nk", basis, delta.double(), basis)
    kept = basis.abs().sum(-2) > 0
    assert (rayleigh[kept] > threshold).all()
    assert (kept.sum(-1) == 9).all()  # the 8 clear ones and the one just above


def test_relative_threshold_ignores_the_feature_scale_and_absolute_does_not():
    delta = symmetric(spectrum("kv", 2))
    for scale in (1e-3, 1e3):
        torch.testing.assert_close(ccr.covariance_bias_basis(scale * delta, top_k=64).abs(),
                                   ccr.covariance_bias_basis(delta, top_k=64).abs(), atol=1e-4, rtol=0)
    counts = [int((ccr.covariance_bias_basis(scale * delta, top_k=64, eps=0.5, eps_mode="absolute").abs().sum(-2)
                   > 0).sum(-1).max()) for scale in (0.1, 1.0, 10.0)]
    assert counts == [3, 13, 23]  # scale * 10 * 0.79^i > 0.5 for i < 2.9, 12.7, 22.5


def test_unknown_eps_mode_is_rejected():
    with pytest.raises(ValueError, match="unknown CCR eps mode"):
        ccr.covariance_bias_basis(torch.eye(3), eps_mode="percent")


def test_statistics_run_in_float32_for_bfloat16_features():
    f, cf, mask, _ = features()
    clean, basis = ccr.counterfactual_covariance_reduction(f.bfloat16(), cf.bfloat16(), mask, mask, torch.ones(3))
    assert clean.dtype == torch.bfloat16 and basis.dtype == torch.float32


def test_unknown_solver_is_rejected():
    with pytest.raises(ValueError, match="unknown CCR solver"):
        ccr.covariance_bias_basis(torch.eye(3), solver="magic")


def test_the_threaded_solve_is_eighs_own_result_split_over_threads():
    """eigh-threads: the same LAPACK call per matrix, the batch split over worker threads (an uneven split here),
    every leading dimension kept; the server offers it as --ccr-solver."""
    from cofact_server.serving.cli import parser as serve_parser

    delta = symmetric(spectrum("kv", 7)).reshape(7, 1, D, D)
    evals, evecs = ccr.eigh_threaded(delta, workers=3)
    reference = torch.linalg.eigh(delta)
    assert evals.shape == (7, 1, D) and evecs.shape == (7, 1, D, D)
    assert torch.equal(evals, reference.eigenvalues) and torch.equal(evecs, reference.eigenvectors)
    assert torch.equal(ccr.covariance_bias_basis(delta, solver="eigh-threads"), ccr.covariance_bias_basis(delta))
    assert serve_parser().parse_args(["--ccr-solver", "eigh-threads"]).ccr_solver == "eigh-threads"


def test_the_subspace_solve_is_fixed_work_on_the_device_with_no_host_sync():
    """No `.item()`, `nonzero` or data-dependent shape: the same ops for any matrices (what CUDA needs to run it
    without a sync, and what a graph could capture); its kept subspace is eigh's on K/V-shaped deltas."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class Ops(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.names = []

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.names.append(func.overloadpacket.__name__)
            return func(*args, **(kwargs or {}))

    runs = []
    for seed in (3, 4):
        delta = symmetric(spectrum("kv", 2), seed=seed)
        with Ops() as ops:
            basis = ccr.covariance_bias_basis(delta, solver="subspace")
        runs.append(ops.names)
        reference = ccr.covariance_bias_basis(delta).double()
        distance = torch.linalg.matrix_norm(basis.double() @ basis.double().mT - reference @ reference.mT, ord=2)
        assert distance.max() < 1e-3
    assert runs[0] == runs[1] and len(runs[0]) > 100
    assert not {"_local_scalar_dense", "item", "nonzero", "masked_select"} & set(runs[0])
