"""RISE objectives (Eq. 13-22): values against hand computations and slow references."""

import math

import pytest
import torch

from wamlab.models.rise import losses as L


def simplex_projection(z: torch.Tensor, iters: int = 200) -> torch.Tensor:
    """Slow, obviously correct sparsemax: bisection on the threshold t of max(z - t, 0)."""
    lo, hi = z.min() - 1.0, z.max()
    for _ in range(iters):
        t = (lo + hi) / 2
        if (z - t).clamp_min(0).sum() > 1:
            lo = t
        else:
            hi = t
    return (z - (lo + hi) / 2).clamp_min(0)


def test_responsibilities_equal_sparsemax_of_negative_losses_over_beta_by_hand():
    # z = -L / beta = [-0.2, -0.6, -0.4]; all three in the support, t = (-1.2 - 1) / 3
    losses = torch.tensor([[0.1, 0.3, 0.2]], dtype=torch.float64)
    r = L.responsibilities(losses, beta=0.5)
    t = (-1.2 - 1.0) / 3
    want = torch.tensor([[-0.2 - t, -0.6 - t, -0.4 - t]], dtype=torch.float64)
    assert torch.allclose(r, want, atol=1e-12)
    assert torch.allclose(want, torch.tensor([[8 / 15, 2 / 15, 5 / 15]], dtype=torch.float64))


@pytest.mark.parametrize("beta", [0.03, 0.3, 3.0])
def test_responsibilities_match_a_bisection_simplex_projection(beta):
    g = torch.Generator().manual_seed(1)
    losses = torch.rand(20, 4, generator=g, dtype=torch.float64)
    r = L.responsibilities(losses, beta)
    for b in range(20):
        assert torch.allclose(r[b], simplex_projection(-losses[b] / beta), atol=1e-9)
    assert torch.allclose(r.sum(-1), torch.ones(20, dtype=torch.float64))
    assert bool((r >= 0).all())


def test_small_beta_gives_one_hot_on_the_best_expert_and_large_beta_uniform():
    g = torch.Generator().manual_seed(2)
    losses = torch.rand(50, 3, generator=g, dtype=torch.float64) + 0.1
    hard = L.responsibilities(losses, beta=1e-6)
    assert torch.equal(hard, torch.nn.functional.one_hot(losses.argmin(-1), 3).to(hard.dtype))
    soft = L.responsibilities(losses, beta=1e6)
    assert torch.allclose(soft, torch.full_like(soft, 1 / 3), atol=1e-6)


def test_stop_gradient_no_gradient_reaches_the_responsibilities():
    losses = torch.tensor([[0.2, 0.5], [0.9, 0.4], [0.3, 0.31]], requires_grad=True)
    r = L.responsibilities(losses, beta=0.1)
    assert not r.requires_grad and r.grad_fn is None
    # Eq. 15 with r held constant: d/dL mean_b sum_i r_i L_i = r / B exactly
    loss, parts = L.rise_objective(losses, torch.log(torch.full((3, 2), 0.5)), beta=0.1, warm=False,
                                   lambda_meta=0.0)
    loss.backward()
    assert torch.allclose(losses.grad, parts["resp"] / 3, atol=1e-7)
    assert torch.allclose(parts["resp"], r)


def test_meta_loss_is_cross_entropy_and_its_logit_gradient_is_softmax_minus_r():
    logits = torch.tensor([[0.3, -1.0], [2.0, 0.5]], requires_grad=True)
    r = torch.tensor([[1.0, 0.0], [0.25, 0.75]])
    loss = L.meta_loss(r, torch.log_softmax(logits, -1))
    p = torch.softmax(logits.detach(), -1)
    want = -(r * p.log()).sum(-1).mean()
    assert math.isclose(float(loss.detach()), float(want), rel_tol=1e-6)
    loss.backward()
    assert torch.allclose(logits.grad, (p - r) / 2, atol=1e-6)


def test_energy_pseudo_responsibility_by_hand():
    # one chunk of 2 valid steps + 1 padded step; upper dims 0..2, lower dims 2..3
    a = torch.tensor([[[3.0, 4.0, 1.0], [0.0, 0.0, 3.0], [100.0, 100.0, 100.0]]])
    valid = torch.tensor([[True, True, False]])
    stats = L.EnergyStats(mu_upper=torch.zeros(2), mu_lower=torch.zeros(1), sigma_upper=5.0, sigma_lower=2.0)
    r = L.energy_pseudo_responsibility(a, valid, stats, alpha=2.0, upper=slice(0, 2), lower=slice(2, 3))
    e_up = (5 / 5 + 0 / 5) / 2  # 0.5
    e_lo = (1 / 2 + 3 / 2) / 2  # 1.0
    want = torch.softmax(torch.tensor([2.0 * e_lo, 2.0 * e_up]), -1)
    assert torch.allclose(r[0], want)
    assert float(r[0, 0]) > 0.5  # lower-body activity dominates -> the locomotion expert


def test_align_loss_is_kl_and_zero_when_equal():
    p = torch.tensor([[0.7, 0.3]])
    r = torch.tensor([[0.4, 0.6]])
    want = 0.7 * math.log(0.7 / 0.4) + 0.3 * math.log(0.3 / 0.6)
    assert math.isclose(float(L.align_loss(p, r, eps=1e-9)), want, rel_tol=1e-5)
    assert float(L.align_loss(p, p, eps=1e-9)) < 1e-7
    # sparsemax zeros are floored, never infinite
    assert math.isfinite(float(L.align_loss(p, torch.tensor([[1.0, 0.0]]), eps=1e-4)))


def test_warmup_objective_uses_the_pseudo_responsibility_and_aligns_through_r():
    losses = torch.tensor([[0.30, 0.35], [0.6, 0.5]], requires_grad=True)
    pseudo = torch.tensor([[0.2, 0.8], [0.9, 0.1]])
    log_g = torch.log(torch.tensor([[0.5, 0.5], [0.3, 0.7]]))
    loss, parts = L.rise_objective(losses, log_g, beta=0.5, warm=True, pseudo=pseudo, lambda_exp=1.0,
                                   lambda_meta=2.0, lambda_align=0.5)
    want_exp = float((pseudo * losses.detach()).sum(-1).mean())
    want_meta = float(-(pseudo * log_g).sum(-1).mean())
    assert math.isclose(float(parts["exp"].detach()), want_exp, rel_tol=1e-6)
    assert math.isclose(float(parts["meta"].detach()), want_meta, rel_tol=1e-6)
    r = L.responsibilities(losses, 0.5)
    assert math.isclose(float(parts["align"].detach()), float(L.align_loss(pseudo, r)), rel_tol=1e-5)
    assert math.isclose(float(loss.detach()), want_exp + 2 * want_meta + 0.5 * float(parts["align"].detach()), rel_tol=1e-6)
    loss.backward()
    # the KL term adds a gradient beyond Eq. 18's pseudo / B (r is in its support here)
    assert not torch.allclose(losses.grad, pseudo / 2)
    with pytest.raises(ValueError, match="pseudo"):
        L.rise_objective(losses, log_g, beta=0.5, warm=True)


def test_per_expert_losses_mask_padded_steps():
    target = torch.zeros(2, 3, 1)
    p0 = torch.tensor([[[1.0], [1.0], [9.0]], [[2.0], [0.0], [0.0]]])
    p1 = torch.zeros(2, 3, 1)
    valid = torch.tensor([[True, True, False], [True, True, True]])
    out = L.per_expert_losses([p0, p1], target, valid)
    assert out.shape == (2, 2)
    assert torch.allclose(out, torch.tensor([[1.0, 0.0], [4 / 3, 0.0]]))
