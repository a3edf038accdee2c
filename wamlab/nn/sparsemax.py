"""Sparsemax (Martins & Astudillo, 2016) and RISE's tempered responsibilities.

``sparsemax(z)`` is the Euclidean projection of the score vector ``z`` onto the
probability simplex::

    sparsemax(z) = argmin_{p in simplex} ||p - z||^2 = max(z - t(z), 0)

where the threshold ``t(z)`` makes the output sum to one. With ``z`` sorted in
decreasing order ``z_(1) >= z_(2) >= ...``, the support size is
``k* = max{k : 1 + k * z_(k) > sum_{j<=k} z_(j)}`` and
``t(z) = (sum_{j<=k*} z_(j) - 1) / k*`` (the paper's Alg. 1). Unlike softmax the
output can be exactly zero: scores more than ``t`` below the top are dropped.

Backward (derived in the paper): with ``s`` the 0/1 indicator of the support
``S = {i : p_i > 0}``, the Jacobian is ``diag(s) - s s^T / |S|``, so

    grad_z = s * (g - <s, g> / |S|)

computed exactly in closed form (no autograd through the sort).

RISE Sec. IV-B, Eq. 14 turns per-expert flow-matching losses ``L^(i)`` into
responsibilities ``r = sparsemax(-(1 / beta) * [L^(0), ..., L^(M-1)])``: the
temperature divides the scores before the projection. Small ``beta`` -> sparse
(one-hot at the lowest loss in the limit); large ``beta`` -> dense (uniform in the
limit). :func:`sparsemax_with_temperature` computes ``sparsemax(x / beta)``, so RISE
passes ``x = -losses``.

The implementation uses only torch ops on the input's device (CPU / CUDA), any
``dim``, and float16 / bfloat16 inputs are computed in float32 internally.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["Sparsemax", "sparsemax", "sparsemax_with_temperature"]


def _check_dim(x: Tensor, dim: int) -> int:
    if not isinstance(dim, int) or isinstance(dim, bool):
        raise ValueError(f"dim must be an int, got {dim!r}")
    if x.ndim == 0:
        raise ValueError("x must have at least one dimension, got a 0-d tensor")
    if not -x.ndim <= dim < x.ndim:
        raise ValueError(
            f"dim must be in [{-x.ndim}, {x.ndim}) for x of shape {tuple(x.shape)}, got {dim}"
        )
    dim = dim % x.ndim
    if x.shape[dim] == 0:
        raise ValueError(f"x must have a non-empty dimension dim={dim}, got shape {tuple(x.shape)}")
    if not x.dtype.is_floating_point:
        raise ValueError(f"x must be floating point, got {x.dtype}")
    return dim


def _sparsemax_forward(x: Tensor, dim: int) -> Tensor:
    """Sort-based threshold (Martins & Astudillo Alg. 1) along ``dim``."""
    work = x.float() if x.dtype in (torch.float16, torch.bfloat16) else x
    z = work - work.amax(dim=dim, keepdim=True)  # shift invariance: improves conditioning
    z_sorted, _ = torch.sort(z, dim=dim, descending=True)
    cumsum = z_sorted.cumsum(dim=dim)
    shape = [1] * z.ndim
    shape[dim] = z.shape[dim]
    k = torch.arange(1, z.shape[dim] + 1, device=z.device, dtype=z.dtype).view(shape)
    in_support = 1.0 + k * z_sorted > cumsum  # a prefix of the sorted order; k = 1 always
    k_star = in_support.sum(dim=dim, keepdim=True).clamp_min(1)
    threshold = (cumsum.gather(dim, k_star - 1) - 1.0) / k_star.to(z.dtype)
    return (z - threshold).clamp_min(0.0).to(x.dtype)


class _SparsemaxFunction(torch.autograd.Function):
    """Sparsemax with its exact Jacobian-vector product in backward."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x: Tensor, dim: int) -> Tensor:
        return _sparsemax_forward(x, dim)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _, dim = inputs
        ctx.dim = dim
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad_output: Tensor):
        (p,) = ctx.saved_tensors
        dim = ctx.dim
        support = p > 0
        size = support.sum(dim=dim, keepdim=True).to(grad_output.dtype)
        g = torch.where(support, grad_output, torch.zeros_like(grad_output))
        mean_on_support = g.sum(dim=dim, keepdim=True) / size
        grad_x = torch.where(support, grad_output - mean_on_support, torch.zeros_like(grad_output))
        return grad_x, None


def sparsemax(x: Tensor, dim: int = -1) -> Tensor:
    """Sparsemax along ``dim``: Euclidean projection of ``x`` onto the simplex.

    Args:
        x: floating Tensor of any shape (``-inf`` entries get probability 0, as long as
            each slice has one finite entry).
        dim: the dimension that is normalised.

    Returns:
        Tensor of x's shape, non-negative, summing to 1 along ``dim``, possibly with
        exact zeros. Differentiable with the closed-form Jacobian
        ``diag(s) - s s^T / |S|``.
    """
    dim = _check_dim(x, dim)
    return _SparsemaxFunction.apply(x, dim)


def sparsemax_with_temperature(x: Tensor, beta: float | Tensor, dim: int = -1) -> Tensor:
    """``sparsemax(x / beta)``: RISE Eq. 14 with scores ``x`` (pass ``x = -losses``).

    Args:
        x: floating Tensor of scores (higher = more responsible).
        beta: temperature > 0, a Python number or a tensor broadcastable to ``x`` (e.g.
            per-sample [B, 1]); small values give sparser outputs.
        dim: the dimension that is normalised (the experts' dimension).

    Returns:
        Tensor of x's shape on the simplex along ``dim``.
    """
    if isinstance(beta, Tensor):
        if not bool((beta > 0).all()):
            raise ValueError("beta must be > 0 everywhere")
    elif not (isinstance(beta, int | float) and beta > 0):
        raise ValueError(f"beta must be a number > 0, got {beta!r}")
    return sparsemax(x / beta, dim=dim)


class Sparsemax(nn.Module):
    """Module form of :func:`sparsemax` (``dim`` fixed at construction)."""

    def __init__(self, dim: int = -1) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        return sparsemax(x, dim=self.dim)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
