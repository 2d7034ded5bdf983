"""Action-level interventions on random tensors."""

import pytest
import torch

from cofact_server.model.method import guidance as g

H, D_PAD, D = 10, 32, 7


def rand(n=6, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, H, D_PAD, generator=gen), torch.randn(n, H, D_PAD, generator=gen)


def real(v):
    return v[..., :D].reshape(v.shape[0], -1)


def test_perp_is_orthogonal_to_uncond():
    c, u = rand()
    perp = g.orthogonal_component(c, u, D, eps=0.0)
    dots = (real(perp) * real(u)).sum(1)
    assert dots.abs().max() < 1e-4 * real(c).norm(dim=1).max() * real(u).norm(dim=1).max()


def test_projection_is_idempotent():
    c, u = rand()
    proj = c.clone()
    proj[..., :D] = c[..., :D] - g.orthogonal_component(c, u, D, eps=0.0)[..., :D]
    # projecting v_proj again onto v_uncond returns it; its orthogonal part is zero
    assert g.orthogonal_component(proj, u, D, eps=0.0)[..., :D].abs().max() < 1e-5
    perp = g.orthogonal_component(c, u, D, eps=0.0)
    torch.testing.assert_close(g.orthogonal_component(perp, u, D, eps=0.0), perp, atol=1e-5, rtol=1e-5)


def test_opg_formula_and_gamma_zero():
    c, u = rand()
    gamma = torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0, 2.0])
    out = g.opg_velocity(c, u, gamma, D)
    torch.testing.assert_close(out[0], c[0])
    cc, uu = real(c[3:4]), real(u[3:4])
    expected_perp = cc - (cc * uu).sum() / ((uu * uu).sum() + 1e-6) * uu
    torch.testing.assert_close(real(out[3:4]), cc + 2.0 * expected_perp, atol=1e-5, rtol=1e-5)


def test_padded_action_dims_do_not_enter():
    c, u = rand()
    c2, u2 = c.clone(), u.clone()
    c2[..., D:] += 100.0
    u2[..., D:] -= 50.0
    gamma = torch.full((6,), 2.0)
    a, b = g.opg_velocity(c, u, gamma, D), g.opg_velocity(c2, u2, gamma, D)
    torch.testing.assert_close(a[..., :D], b[..., :D])
    # padded dims carry v_cond through untouched
    torch.testing.assert_close(b[..., D:], c2[..., D:])


@pytest.mark.parametrize("mode", [g.MODE_NONE, g.MODE_OPG, g.MODE_CFG, g.MODE_ADD, g.MODE_SUB])
def test_padded_action_dims_keep_v_cond_in_every_mode(mode):
    c, u = rand(3, seed=4)
    out = g.guided_velocity(c, u, torch.full((3,), mode), torch.tensor([0.5, 2.0, 3.0]), D)
    assert torch.equal(out[..., D:], c[..., D:])
    if mode != g.MODE_NONE:  # the real dims are guided
        assert (out[..., :D] - c[..., :D]).abs().min() > 0


def test_degenerate_uncond_keeps_cond_direction():
    c, u = rand(2)
    u[0] = 0.0
    u[1, ..., :D] = 1e-9
    out = g.opg_velocity(c, u, torch.tensor([2.0, 2.0]), D)
    assert torch.isfinite(out).all()
    # no direction to project on: v_perp = v_cond, so v_causal = (1 + gamma) v_cond
    torch.testing.assert_close(out[..., :D], 3.0 * c[..., :D])


def test_batched_equals_per_sample_loop():
    c, u = rand(5)
    mode = torch.tensor([g.MODE_OPG, g.MODE_CFG, g.MODE_ADD, g.MODE_SUB, g.MODE_NONE])
    gamma = torch.tensor([2.0, 1.5, 0.3, 0.7, 9.0])
    out = g.guided_velocity(c, u, mode, gamma, D)
    for i in range(5):
        alone = g.guided_velocity(c[i:i + 1], u[i:i + 1], mode[i:i + 1], gamma[i:i + 1], D)
        torch.testing.assert_close(out[i:i + 1], alone, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out[1, :, :D], (u[1] + 1.5 * (c[1] - u[1]))[:, :D])
    torch.testing.assert_close(out[2, :, :D], (c[2] + 0.3 * u[2])[:, :D])
    torch.testing.assert_close(out[3, :, :D], (c[3] - 0.7 * u[3])[:, :D])
    torch.testing.assert_close(out[4], c[4])


@pytest.mark.parametrize("fn", [g.cfg_velocity])
def test_cfg_gamma_one_is_factual(fn):
    c, u = rand()
    torch.testing.assert_close(fn(c, u, torch.ones(6)), c, atol=1e-6, rtol=1e-6)
