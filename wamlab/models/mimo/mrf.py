"""MRF-Net's multi-receptive-field attention (MIMO §III-B.3, "Multi-Receptive Field Attention Encoding").

"The concatenated sequence is reshaped into 2D feature map F. Total attention heads N_h
are split into GRF and LRF pathways by ratio alpha. GRF captures environmental layout
and global motion temporal correlations via pooling and global attention; LRF performs
attention within local windows (non-overlapping k x k regions from F via average
pooling) [...]. Their outputs are concatenated, fused, and linearly projected to get
O_MRF." And: "The two pathways are dynamically weighted and fused."

How wamlab reads it (choices marked *):

* **Token map** (:class:`TokenMap`): the sequence ``[X_1^vis, ..., X_m^vis, X_q, X_g, X_b,
  X_z]`` is reshaped row-major into a map of width ``w`` (the cameras' grid width), so
  each camera's ``h x w`` grid keeps its layout and the cameras stack vertically; the
  state / latent tokens fill the last row(s), whose unused cells are *pad* cells (never
  attended to, never pooled) *.
* **Heads**: ``n_grf = round(alpha * N_h)`` heads form the GRF path, the other
  ``N_h - n_grf`` the LRF path; queries, keys, values come from one projection of
  width ``d`` whose head slices are split between the paths (so the parameter count does
  not depend on alpha).
* **GRF**: every token queries keys / values of the map average-pooled over
  non-overlapping ``p x p`` cells (``grf_pool = p``; spatial-reduction attention *);
  ``p = 1`` is plain global attention over every token.
* **LRF**: the map is cut into non-overlapping ``k x k`` windows (the regions an
  ``AvgPool2d(k, stride=k, ceil_mode=True)`` averages; edge windows are partial); each
  token attends to the tokens of its own window **and** to the window's average-pooled
  token (the "via average pooling") *. No probability ever crosses a window (tested).
* **Fusion**: the per-token path outputs are weighted by ``2 * softmax(W_f x)`` (one
  weight per path, "dynamically weighted"; ``W_f`` starts at zero, so both weights start at
  1) *, concatenated head-wise and linearly projected. With ``alpha = 0`` or ``1`` only one
  path exists and the layer is exactly window attention or global attention.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from wamlab.nn.attention import CapturableAttention
from wamlab.nn.transformer import FeedForward

__all__ = ["MRFAttention", "MRFBlock", "TokenMap", "pool_matrix", "window_ids"]


def window_ids(height: int, width: int, k: int) -> Tensor:
    """Window index ``[height * width]`` of each cell of a row-major map (``k x k`` windows)."""
    if k < 1:
        raise ValueError(f"window size must be >= 1, got {k}")
    r = torch.arange(height, device="cpu").repeat_interleave(width)
    c = torch.arange(width, device="cpu").repeat(height)
    return (r // k) * math.ceil(width / k) + (c // k)


def pool_matrix(ids: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Average pooling as a matrix: ``(P [W, N], nonempty [W])`` with ``P @ x`` = the mean of
    the valid tokens of each window (rows of empty windows are zero)."""
    n_win = int(ids.max()) + 1 if ids.numel() else 0
    onehot = (ids.unsqueeze(0) == torch.arange(n_win, device=ids.device).unsqueeze(1)) & valid.unsqueeze(0)
    counts = onehot.sum(1)
    p = onehot.float() / counts.clamp(min=1).unsqueeze(1).float()
    return p, counts > 0


class TokenMap(nn.Module):
    """Layout of the MRF token sequence as a 2-D map (see the module docstring).

    Args:
        n_grid_tokens: visual tokens (cameras x grid x grid), placed first.
        n_extra: non-visual tokens (state parts, z) after them.
        width: map width (the grid width).
        window, grf_pool: ``k`` and ``p``.

    Buffers: ``valid [N_map]`` (False on pad cells), ``lrf_ids [N_map]``, the LRF pooling
    matrix ``lrf_pool [W_l, N_map]``, the GRF pooling matrix ``grf_pool [W_g, N_map]`` (empty
    cells dropped) and the LRF mask ``lrf_mask [N_map, N_map + W_l]``.
    """

    def __init__(self, n_grid_tokens: int, n_extra: int, width: int, window: int, grf_pool: int = 1) -> None:
        super().__init__()
        n = n_grid_tokens + n_extra
        self.n_tokens, self.width = n, width
        self.height = math.ceil(n / width)
        self.size = self.height * width
        valid = torch.arange(self.size, device="cpu") < n  # layout tables are built on the CPU
        self.window, self.p = window, grf_pool
        lrf = window_ids(self.height, width, window)
        lp, lne = pool_matrix(lrf, valid)
        gp, gne = pool_matrix(window_ids(self.height, width, grf_pool), valid)
        self.register_buffer("valid", valid, persistent=False)
        self.register_buffer("lrf_ids", lrf, persistent=False)
        self.register_buffer("lrf_pool", lp, persistent=False)
        self.register_buffer("grf_pool", gp[gne], persistent=False)
        # LRF: token i may attend token j (same window, j real) and pooled token w (= its window)
        same = (lrf.unsqueeze(1) == lrf.unsqueeze(0)) & valid.unsqueeze(0)
        to_pool = (lrf.unsqueeze(1) == torch.arange(lp.shape[0], device="cpu").unsqueeze(0)) & lne.unsqueeze(0)
        self.register_buffer("lrf_mask", torch.cat([same, to_pool], dim=1), persistent=False)

    def to_map(self, x: Tensor) -> Tensor:
        """``[B, n_tokens, d] -> [B, size, d]`` (pad cells zero)."""
        pad = self.size - x.shape[1]
        return torch.cat([x, x.new_zeros(x.shape[0], pad, x.shape[2])], dim=1) if pad else x

    def from_map(self, x: Tensor) -> Tensor:
        return x[:, : self.n_tokens]


class MRFAttention(CapturableAttention):
    """GRF/LRF dual-path multi-head attention over a :class:`TokenMap` (``[B, size, d] -> same``).

    ``forward(x, return_probs=True)`` also returns ``{"grf": [B, n_grf, N, W_g] | None,
    "lrf": [B, n_lrf, N, N + W_l] | None}`` (LRF keys: the map's cells, then the pooled
    window tokens). Under :func:`~wamlab.nn.attention.capture_attention` both are recorded
    (GRF first).
    """

    def __init__(self, dim: int, num_heads: int, n_grf_heads: int, layout: TokenMap) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim={dim} must be divisible by num_heads={num_heads}")
        if not 0 <= n_grf_heads <= num_heads:
            raise ValueError(f"n_grf_heads must be in [0, {num_heads}], got {n_grf_heads}")
        self.dim, self.num_heads, self.head_dim = dim, num_heads, dim // num_heads
        self.n_grf, self.n_lrf = n_grf_heads, num_heads - n_grf_heads
        self.layout = layout
        self.q = nn.Linear(dim, dim, bias=False)
        self.k = nn.Linear(dim, dim, bias=False)
        self.v = nn.Linear(dim, dim, bias=False)
        self.proj = nn.Linear(dim, dim)
        self.gate = None
        if self.n_grf and self.n_lrf:
            self.gate = nn.Linear(dim, 2)
            nn.init.zeros_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)

    def _heads(self, t: Tensor, heads: slice) -> Tensor:  # [B, M, dim] -> [B, h, M, Dh]
        return t.unflatten(-1, (self.num_heads, self.head_dim))[:, :, heads].transpose(1, 2)

    def forward(self, x: Tensor, return_probs: bool = False):
        lay = self.layout
        b, n, _ = x.shape
        if n != lay.size:
            raise ValueError(f"MRFAttention: x must be [B, {lay.size}, {self.dim}] (the token map), got {tuple(x.shape)}")
        g, l_ = slice(0, self.n_grf), slice(self.n_grf, self.num_heads)
        q = self.q(x)
        outs, probs = [], {"grf": None, "lrf": None}
        want = self._wants_probs(return_probs)
        if self.n_grf:
            pooled = torch.einsum("wn,bnd->bwd", lay.grf_pool.to(x.dtype), x)
            o, p = self._attend(self._heads(q, g), self._heads(self.k(pooled), g),
                                self._heads(self.v(pooled), g), None, None, want)
            outs.append(o)
            probs["grf"] = p
        if self.n_lrf:
            pooled = torch.einsum("wn,bnd->bwd", lay.lrf_pool.to(x.dtype), x)
            kv = torch.cat([x, pooled], dim=1)
            o, p = self._attend(self._heads(q, l_), self._heads(self.k(kv), l_),
                                self._heads(self.v(kv), l_), lay.lrf_mask, None, want)
            outs.append(o)
            probs["lrf"] = p
        if self.gate is not None:
            w = 2.0 * torch.softmax(self.gate(x).float(), dim=-1).to(x.dtype)  # [B, N, 2]
            outs = [outs[0] * w[..., 0].unsqueeze(1).unsqueeze(-1), outs[1] * w[..., 1].unsqueeze(1).unsqueeze(-1)]
        out = self.proj(torch.cat(outs, dim=1).transpose(1, 2).flatten(2))
        return (out, probs) if return_probs else out


class MRFBlock(nn.Module):
    """Pre-norm block: ``x + MRFAttention(LN(x))``, then ``x + FFN(LN(x))`` on the token map."""

    def __init__(self, dim: int, num_heads: int, n_grf_heads: int, layout: TokenMap, ffn_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MRFAttention(dim, num_heads, n_grf_heads, layout)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, ffn_ratio)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.ffn(self.norm2(x))
