"""Multi-axis rotary position embeddings (RoPE), including LaST 1.0's 4D-RoPE.

RoFormer (Su et al., 2021, Eq. 13-15): the pairs ``(x_{2i}, x_{2i+1})`` of a query/key
of width ``d`` are rotated by the angle ``pos * base^(-2i / d)``, so that
``<R(p) q, R(p') k>`` depends only on ``p - p'``.

LaST 1.0 §III-C (4D-RoPE, Eq. 1): every token carries a coordinate tuple
``p = (n, y, x, tau)`` (sequence, image row, image column, time).  The head dimension is
split into one contiguous subspace per axis, each rotated by its own coordinate with its
own base (``beta_S = 1e6``, ``beta_H = beta_W = 1e4``, ``beta_T = 1e2``) and the subspaces
are concatenated again, so ``q . k = sum_axis <q^axis, k^axis>``.

``MultiAxisRoPE(head_dim, axis_dims, bases)`` generalises this to any number of axes:
``axis_dims`` (each even, summing to ``head_dim``) give the subspace widths in order.
``forward(positions [..., N, A]) -> (cos, sin)``, each ``[..., N, head_dim // 2]`` (one
angle per rotated pair).  ``apply_rope(x [B, H, N, Dh], cos, sin)`` rotates ``x``;
``cos``/``sin`` of shape ``[N, Dh/2]`` are shared by the batch, ``[B, N, Dh/2]`` are
per-sample (the head axis is inserted), ``[B, H, N, Dh/2]`` are used as given.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "LAST_4D_AXES",
    "LAST_4D_BASES",
    "MultiAxisRoPE",
    "apply_rope",
    "last_4d_rope",
    "last_4d_split",
]

LAST_4D_AXES: tuple[str, ...] = ("sequence", "height", "width", "time")
"""Axis order of LaST 1.0's coordinate tuple ``p = (n, y, x, tau)`` (§III-C.1)."""

LAST_4D_BASES: tuple[float, ...] = (1e6, 1e4, 1e4, 1e2)
"""RoPE bases per axis from LaST 1.0 §III-C.2: beta_S = 1e6, beta_H = beta_W = 1e4, beta_T = 1e2."""


class MultiAxisRoPE(nn.Module):
    """Rotary embedding whose head dimension is split into per-axis subspaces.

    Axis ``a`` owns the contiguous channels ``[offset_a, offset_a + axis_dims[a])`` of
    every head; inside it, pair ``i`` rotates by ``pos_a * bases[a] ** (-2 i / axis_dims[a])``.
    """

    inv_freq: Tensor
    axis_of_pair: Tensor

    def __init__(self, head_dim: int, axis_dims: Sequence[int], bases: Sequence[float]) -> None:
        super().__init__()
        axis_dims = [int(d) for d in axis_dims]
        bases = [float(b) for b in bases]
        if head_dim <= 0 or head_dim % 2 != 0:
            raise ValueError(f"head_dim must be a positive even number, got {head_dim}")
        if len(axis_dims) == 0:
            raise ValueError("axis_dims must name at least one axis")
        if len(bases) != len(axis_dims):
            raise ValueError(
                f"bases must have one entry per axis: got {len(bases)} bases for "
                f"{len(axis_dims)} axis_dims"
            )
        for a, d in enumerate(axis_dims):
            if d <= 0 or d % 2 != 0:
                raise ValueError(f"axis_dims[{a}] must be a positive even number, got {d}")
        if sum(axis_dims) != head_dim:
            raise ValueError(
                f"axis_dims must sum to head_dim={head_dim}, got {axis_dims} (sum {sum(axis_dims)})"
            )
        for a, b in enumerate(bases):
            if b <= 0:
                raise ValueError(f"bases[{a}] must be positive, got {b}")
        self.head_dim = head_dim
        self.axis_dims = tuple(axis_dims)
        self.bases = tuple(bases)
        inv_freqs, axis_ids = [], []
        for a, (d, b) in enumerate(zip(axis_dims, bases)):
            i = torch.arange(d // 2, dtype=torch.float64)
            inv_freqs.append(b ** (-2.0 * i / d))
            axis_ids.append(torch.full((d // 2,), a, dtype=torch.long))
        self.register_buffer("inv_freq", torch.cat(inv_freqs).float(), persistent=False)
        self.register_buffer("axis_of_pair", torch.cat(axis_ids), persistent=False)

    @property
    def num_axes(self) -> int:
        return len(self.axis_dims)

    def forward(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """``positions [..., N, A]`` (int or float) -> ``(cos, sin)``, each ``[..., N, head_dim/2]``.

        With a single axis, ``positions`` may also be ``[N]``.
        """
        if self.num_axes == 1 and positions.ndim == 1:
            positions = positions[:, None]
        if positions.ndim < 2 or positions.shape[-1] != self.num_axes:
            raise ValueError(
                f"positions must have shape [..., N, {self.num_axes}] (one coordinate per "
                f"axis), got {tuple(positions.shape)}"
            )
        pos = positions.to(device=self.inv_freq.device, dtype=torch.float32)
        angles = pos[..., self.axis_of_pair] * self.inv_freq  # [..., N, head_dim/2]
        return torch.cos(angles), torch.sin(angles)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate pairs ``(x_{2i}, x_{2i+1})`` of ``x [B, H, N, Dh]`` by the angles behind cos/sin."""
    if x.ndim != 4:
        raise ValueError(f"x must have shape [B, H, N, Dh], got {tuple(x.shape)}")
    if cos.shape != sin.shape:
        raise ValueError(f"cos and sin shapes differ: {tuple(cos.shape)} vs {tuple(sin.shape)}")
    if x.shape[-1] % 2 != 0 or cos.shape[-1] * 2 != x.shape[-1]:
        raise ValueError(
            f"cos/sin last dim must be head_dim/2 = {x.shape[-1] / 2}, got {cos.shape[-1]}"
        )
    if cos.shape[-2] != x.shape[-2]:
        raise ValueError(
            f"cos/sin cover {cos.shape[-2]} positions but x has N={x.shape[-2]} tokens"
        )
    if cos.ndim == 3:  # [B, N, Dh/2]: insert the head axis
        cos, sin = cos[:, None], sin[:, None]
    elif cos.ndim not in (2, 4):
        raise ValueError(
            f"cos/sin must be [N, Dh/2], [B, N, Dh/2] or [B, H, N, Dh/2], got {tuple(cos.shape)}"
        )
    xf = x.float().unflatten(-1, (-1, 2))  # [B, H, N, Dh/2, 2]
    x0, x1 = xf[..., 0], xf[..., 1]
    cos, sin = cos.to(xf.dtype), sin.to(xf.dtype)
    out = torch.stack([x0 * cos - x1 * sin, x0 * sin + x1 * cos], dim=-1)
    return out.flatten(-2).to(x.dtype)


def last_4d_split(head_dim: int) -> tuple[int, int, int, int]:
    """Widths of the (sequence, height, width, time) subspaces used by ``last_4d_rope``.

    The paper does not state the split.  Our rule: the ``head_dim / 2`` rotation pairs are
    shared equally among the four axes; leftover pairs (when ``head_dim`` is not a
    multiple of 8) go to the sequence axis.  E.g. 128 -> (32, 32, 32, 32),
    64 -> (16, 16, 16, 16), 36 -> (12, 8, 8, 8).
    """
    if head_dim < 8 or head_dim % 2 != 0:
        raise ValueError(f"head_dim must be an even number >= 8 for 4D-RoPE, got {head_dim}")
    pairs = head_dim // 2
    each, extra = divmod(pairs, 4)
    return (2 * (each + extra), 2 * each, 2 * each, 2 * each)


def last_4d_rope(head_dim: int) -> MultiAxisRoPE:
    """LaST 1.0's 4D-RoPE over ``(n, y, x, tau)`` with ``LAST_4D_BASES`` and ``last_4d_split``."""
    return MultiAxisRoPE(head_dim, last_4d_split(head_dim), LAST_4D_BASES)
