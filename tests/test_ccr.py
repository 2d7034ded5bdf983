"""Feature-level intervention (CCR) on random tensors."""

import pytest
import torch

from cofact_server import ccr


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


def test_statistics_run_in_float32_for_bfloat16_features():
    f, cf, mask, _ = features()
    clean, basis = ccr.counterfactual_covariance_reduction(f.bfloat16(), cf.bfloat16(), mask, mask, torch.ones(3))
    assert clean.dtype == torch.bfloat16 and basis.dtype == torch.float32


def test_unknown_solver_is_rejected():
    with pytest.raises(ValueError, match="unknown CCR solver"):
        ccr.covariance_bias_basis(torch.eye(3), solver="magic")
