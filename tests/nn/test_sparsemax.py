"""Tests for wamlab.nn.sparsemax against a slow, obviously-correct reference."""

from __future__ import annotations

import inspect

import pytest
import torch

from wamlab.nn import sparsemax as sparsemax_module
from wamlab.nn.sparsemax import Sparsemax, sparsemax, sparsemax_with_temperature


def _reference(z: list[float]) -> list[float]:
    """Euclidean projection onto the simplex by bisection on the threshold t:
    sum_i max(z_i - t, 0) is continuous and decreasing in t, equal to 1 at the answer."""
    lo, hi = min(z) - 1.0, max(z)  # sum >= 1 at lo, = 0 at hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if sum(max(v - mid, 0.0) for v in z) > 1.0:
            lo = mid
        else:
            hi = mid
    t = 0.5 * (lo + hi)
    return [max(v - t, 0.0) for v in z]


def _reference_rows(x: torch.Tensor) -> torch.Tensor:
    rows = [_reference(row) for row in x.reshape(-1, x.shape[-1]).tolist()]
    return torch.tensor(rows, dtype=torch.float64).reshape(x.shape)


def test_matches_reference_and_lies_on_simplex():
    g = torch.Generator().manual_seed(0)
    for scale in (0.1, 1.0, 5.0):
        x = scale * torch.randn(16, 7, dtype=torch.float64, generator=g)
        p = sparsemax(x)
        torch.testing.assert_close(p, _reference_rows(x), atol=1e-10, rtol=0)
        assert torch.all(p >= 0)
        torch.testing.assert_close(p.sum(-1), torch.ones(16, dtype=torch.float64))
    p32 = sparsemax(torch.randn(4, 9, generator=g))
    assert p32.dtype == torch.float32
    torch.testing.assert_close(p32.sum(-1), torch.ones(4))


def test_sparse_for_large_gaps_and_limits():
    p = sparsemax(torch.tensor([3.0, 0.0, -1.0]))
    assert torch.equal(p, torch.tensor([1.0, 0.0, 0.0]))
    p = sparsemax(torch.tensor([1.0, 0.8, -5.0, -6.0]))
    assert p[2] == 0 and p[3] == 0 and p[0] > p[1] > 0
    # equal scores -> uniform (like softmax)
    torch.testing.assert_close(sparsemax(torch.full((2, 5), 0.3)), torch.full((2, 5), 0.2))
    # two classes: sparsemax([z, 0]) is the hard sigmoid clip((z + 1) / 2, 0, 1)
    z = torch.linspace(-2, 2, 41, dtype=torch.float64)
    two = sparsemax(torch.stack([z, torch.zeros_like(z)], dim=-1))
    torch.testing.assert_close(two[:, 0], ((z + 1) / 2).clamp(0, 1))
    # -inf scores get exactly zero probability
    p = sparsemax(torch.tensor([0.0, float("-inf"), 0.5]))
    assert p[1] == 0 and torch.isfinite(p).all()


def test_temperature_follows_rise_eq14():
    losses = torch.tensor([[0.2, 0.5, 0.9], [1.0, 1.0, 1.0]])
    r = sparsemax_with_temperature(-losses, 0.25)
    torch.testing.assert_close(r, sparsemax(-losses / 0.25))
    assert r[0].argmax() == 0  # lowest loss is most responsible
    # small beta -> one-hot at the lowest loss, large beta -> uniform (softmax-like limits)
    assert torch.equal(sparsemax_with_temperature(-losses[:1], 1e-3), torch.tensor([[1.0, 0, 0]]))
    torch.testing.assert_close(
        sparsemax_with_temperature(-losses[:1], 1e4), torch.full((1, 3), 1 / 3), atol=1e-4, rtol=0
    )
    # sparser as beta shrinks
    nnz = [int((sparsemax_with_temperature(-losses[0], b) > 0).sum()) for b in (10.0, 0.4, 0.1)]
    assert nnz == sorted(nnz, reverse=True) and nnz[0] == 3 and nnz[-1] == 1
    # per-sample tensor temperature broadcasts
    rb = sparsemax_with_temperature(-losses, torch.tensor([[0.25], [2.0]]))
    torch.testing.assert_close(rb[0], r[0])
    with pytest.raises(ValueError, match="beta"):
        sparsemax_with_temperature(losses, 0.0)
    with pytest.raises(ValueError, match="beta"):
        sparsemax_with_temperature(losses, torch.tensor([1.0, -1.0, 1.0]))


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(1)
    x = (2 * torch.randn(4, 6, dtype=torch.float64, generator=g)).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: sparsemax(t, -1), (x,))
    assert torch.autograd.gradcheck(lambda t: sparsemax(t, 0), (x,))
    assert torch.autograd.gradgradcheck(lambda t: sparsemax(t, -1), (x,))
    beta = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t, b: sparsemax_with_temperature(t, b), (x, beta))


def test_backward_is_closed_form_jacobian():
    x = torch.tensor([1.0, 0.8, 0.1, -3.0], dtype=torch.float64, requires_grad=True)
    p = sparsemax(x)
    s = (p > 0).double()
    jac = torch.diag(s) - torch.outer(s, s) / s.sum()
    full = torch.autograd.functional.jacobian(sparsemax, x.detach())
    torch.testing.assert_close(full, jac)


def test_invariant_to_constant_shift():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(5, 8, dtype=torch.float64, generator=g)
    torch.testing.assert_close(sparsemax(x + 1e3), sparsemax(x), atol=1e-10, rtol=0)
    torch.testing.assert_close(sparsemax(x - 7.5), sparsemax(x), atol=1e-12, rtol=0)


def test_any_dim_module_and_half_precision():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 5, 3, 4, generator=g)
    for dim in range(-4, 4):
        expect = sparsemax(x.movedim(dim, -1), -1).movedim(-1, dim)
        torch.testing.assert_close(sparsemax(x, dim), expect)
        torch.testing.assert_close(sparsemax(x, dim).sum(dim), torch.ones_like(x.sum(dim)))
    assert torch.equal(Sparsemax(dim=1)(x), sparsemax(x, 1))
    torch.testing.assert_close(torch.func.vmap(sparsemax)(x), sparsemax(x))
    ph = sparsemax(x.to(torch.bfloat16))
    assert ph.dtype == torch.bfloat16
    torch.testing.assert_close(ph.float(), sparsemax(x), atol=2e-2, rtol=0)
    with pytest.raises(ValueError, match="dim"):
        sparsemax(x, 4)
    with pytest.raises(ValueError):
        sparsemax(torch.tensor(1.0))


def test_device_agnostic_code():
    # the module never touches numpy and builds its helper tensors on x's device
    assert "numpy" not in inspect.getsource(sparsemax_module)
    x = torch.randn(3, 4, device="meta")
    assert sparsemax(x).device.type == "meta"
    if torch.cuda.is_available():
        xc = torch.randn(3, 4, device="cuda", requires_grad=True)
        sparsemax(xc).sum().backward()
        torch.testing.assert_close(sparsemax(xc).cpu(), sparsemax(xc.detach().cpu()))
