"""Timestep / position embeddings and adaLN modulation.

Implements the pieces of DiT (Peebles & Xie, "Scalable Diffusion Models with
Transformers", 2023, §3.2 "adaLN-Zero") that every wamlab flow model shares:

* ``timestep_embedding(t, dim)``: the sinusoidal frequency embedding of a scalar time,
  ``[cos(t * f_0), ..., cos(t * f_{h-1}), sin(t * f_0), ..., sin(t * f_{h-1})]`` with
  ``h = dim // 2`` and ``f_i = exp(-ln(max_period) * i / h)``; an odd ``dim`` gets one
  trailing zero channel.  Shapes: ``t [B] -> [B, dim]``.
* ``TimestepEmbedder``: sinusoid -> Linear -> SiLU -> Linear (``[B] -> [B, hidden_dim]``).
* ``AdaLNModulation``: SiLU -> zero-initialised Linear producing ``n_chunks`` vectors
  ``[B, dim]`` (shift / scale / gate ...), so a block starts as the identity (adaLN-Zero).
* ``modulate(x, shift, scale) = x * (1 + scale) + shift`` broadcast over tokens
  (``x [B, N, D]``, ``shift, scale [B, D]``).
* ``sinusoidal_positions_1d(n, dim) -> [n, dim]`` and ``sinusoidal_positions_2d(h, w, dim)
  -> [h * w, dim]`` (row-major tokens, first half of the channels encodes y, second half x),
  fixed positional embeddings as used by MIMO's and Being-M0.7's token embedders.

Time scale.  DiT feeds integer diffusion steps ``t in [0, 1000)``.  wamlab's flow time is
``tau in [0, 1]`` (see ``wamlab/nn/flow.py``); with such small arguments the embedding is
almost constant across ``tau``, so callers must scale it.  ``timestep_embedding`` takes a
``scale`` argument (default 1.0, the plain DiT formula) and ``TimestepEmbedder`` defaults
to ``scale=1000.0`` so that ``tau in [0, 1]`` behaves like DiT's step index.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = [
    "AdaLNModulation",
    "TimestepEmbedder",
    "modulate",
    "sinusoidal_positions_1d",
    "sinusoidal_positions_2d",
    "timestep_embedding",
]


def timestep_embedding(
    t: Tensor, dim: int, max_period: float = 10000.0, scale: float = 1.0
) -> Tensor:
    """Sinusoidal embedding of times ``t [B]`` -> ``[B, dim]`` (float32), cos half first.

    ``scale`` multiplies ``t`` first (use ``scale=1000`` for flow time ``tau in [0, 1]``).
    """
    if dim <= 0:
        raise ValueError(f"dim must be positive, got {dim}")
    if max_period <= 0:
        raise ValueError(f"max_period must be positive, got {max_period}")
    if t.ndim != 1:
        raise ValueError(f"t must be a 1-D tensor [B], got shape {tuple(t.shape)}")
    half = dim // 2
    i = torch.arange(half, device=t.device, dtype=torch.float32)
    freqs = torch.exp(-math.log(max_period) * i / max(half, 1))
    args = (t.to(torch.float32) * scale)[:, None] * freqs[None, :]  # [B, half]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2 == 1:
        emb = torch.cat([emb, emb.new_zeros(emb.shape[0], 1)], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """DiT timestep embedder: ``t [B] -> [B, hidden_dim]``.

    ``scale`` (default 1000) multiplies ``t`` before the sinusoid, so flow time in [0, 1]
    spans the same range as DiT's integer steps; pass ``scale=1.0`` for integer steps.
    """

    def __init__(
        self,
        hidden_dim: int,
        freq_dim: int = 256,
        max_period: float = 10000.0,
        scale: float = 1000.0,
    ) -> None:
        super().__init__()
        if hidden_dim <= 0:
            raise ValueError(f"hidden_dim must be positive, got {hidden_dim}")
        if freq_dim <= 0:
            raise ValueError(f"freq_dim must be positive, got {freq_dim}")
        self.freq_dim = freq_dim
        self.max_period = max_period
        self.scale = scale
        self.mlp = nn.Sequential(
            nn.Linear(freq_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )
        for layer in (self.mlp[0], self.mlp[2]):
            nn.init.normal_(layer.weight, std=0.02)  # as in DiT's initialize_weights
            nn.init.zeros_(layer.bias)

    def forward(self, t: Tensor) -> Tensor:
        freq = timestep_embedding(t, self.freq_dim, self.max_period, self.scale)
        return self.mlp(freq.to(self.mlp[0].weight.dtype))


class AdaLNModulation(nn.Module):
    """SiLU -> Linear(cond_dim, n_chunks * dim), zero-initialised (adaLN-Zero).

    ``forward(c [B, cond_dim]) -> tuple of n_chunks tensors [B, dim]``; all zeros at init.
    """

    def __init__(self, cond_dim: int, dim: int, n_chunks: int) -> None:
        super().__init__()
        if cond_dim <= 0:
            raise ValueError(f"cond_dim must be positive, got {cond_dim}")
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        if n_chunks <= 0:
            raise ValueError(f"n_chunks must be positive, got {n_chunks}")
        self.n_chunks = n_chunks
        self.act = nn.SiLU()
        self.linear = nn.Linear(cond_dim, n_chunks * dim)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, c: Tensor) -> tuple[Tensor, ...]:
        if c.ndim != 2:
            raise ValueError(f"cond must have shape [B, cond_dim], got {tuple(c.shape)}")
        return self.linear(self.act(c)).chunk(self.n_chunks, dim=-1)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """``x [B, N, D] * (1 + scale [B, D]) + shift [B, D]`` (per-sample, shared by tokens)."""
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


def sinusoidal_positions_1d(
    n: int,
    dim: int,
    max_period: float = 10000.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Fixed positions 0..n-1 embedded as ``timestep_embedding`` (cos half, sin half): [n, dim]."""
    if n < 0:
        raise ValueError(f"n must be non-negative, got {n}")
    pos = torch.arange(n, device=device, dtype=torch.float32)
    return timestep_embedding(pos, dim, max_period).to(dtype)


def sinusoidal_positions_2d(
    h: int,
    w: int,
    dim: int,
    max_period: float = 10000.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """2-D grid positions: ``[h * w, dim]``, token ``y * w + x`` = ``[emb_1d(y), emb_1d(x)]``.

    Channels ``[:dim // 2]`` encode the row y, ``[dim // 2:]`` the column x (each half with
    the 1-D formula), as in MAE/MIMO's 2-D sin-cos embeddings.
    """
    if h < 0 or w < 0:
        raise ValueError(f"h and w must be non-negative, got h={h}, w={w}")
    if dim <= 0 or dim % 2 != 0:
        raise ValueError(f"dim must be a positive even number for 2-D positions, got {dim}")
    emb_y = sinusoidal_positions_1d(h, dim // 2, max_period, device)  # [h, dim/2]
    emb_x = sinusoidal_positions_1d(w, dim // 2, max_period, device)  # [w, dim/2]
    grid = torch.cat(
        [
            emb_y[:, None, :].expand(h, w, dim // 2),
            emb_x[None, :, :].expand(h, w, dim // 2),
        ],
        dim=-1,
    )
    return grid.reshape(h * w, dim).to(dtype)
