"""ECM-Net, MIMO's linear-complexity CVAE encoder (§III-B.2), and the variants it is compared with.

The paper's text is the spec ("the specific process is as follows"), step by step:

1. "the input action sequence ``a_{t:t+K}`` and current state ``q_t`` are projected into an
   embedding space via independent linear layers" -> ``X = [W_s q_t, W_a a_1, ..., W_a a_K]``
   ``[B, 1 + K, d]`` (+ fixed 1-D sin-cos positions, so the order of the actions is known);
2. "after processing by convolutional and normalization layers with residual connections"
   -> ``X <- X + GELU(LN(Conv1d_k(X)))`` along the sequence (:class:`ConvResidual`, a
   depthwise temporal convolution of kernel ``k``, then a pointwise linear);
3. "linearly projected to generate Query (Q) and Key (K)" -> ``Q = X W_q``, ``K = X W_k``;
4. "a learnable parameter vector ``w_a``: ``Q_a = Q w_a``, and a global query vector is
   generated through weighted summation" -> ``alpha = softmax_i(Q_i . w_a / sqrt(d))``,
   ``g = sum_i alpha_i Q_i`` ``[B, d]`` (padded chunk steps get no weight);
5. "element-wise multiplied with K; the result, after linear projection, normalization,
   is added back to the original Q" -> ``O = Q + LN(W_p (g * K_i))``;
6. "the output dimension is adjusted via a linear layer to obtain the latent space
   representation" -> ``[mu, log sigma^2] = W_o mean_i(O_i)`` (mean over unpadded tokens).

Choices where the text is silent (documented here, compared in the encoder ablation of
the bench and notebook): the softmax in step 4 (SwiftFormer, whose efficient additive
attention this is, L2-normalises instead -- that is the ``"swiftformer"`` variant); a
depthwise temporal conv in step 2; mean pooling in step 6 (the paper has no CLS token);
stacking ``n_layers`` blocks feeds ``O`` (plus a pre-norm feed-forward) into the next.
Every operation is O(N d) or O(N d^2) in the sequence length N: the cost is linear in N.

Variants (``MIMOConfig.encoder``), all with the same embedding, pooling and head:

* ``"softmax"``: ACT's encoder, pre-norm transformer blocks (quadratic in N);
* ``"fastformer"`` (Wu et al. 2021): ``Q, K, V``; global query ``g_q = sum softmax(Q w_q) Q``,
  ``P = g_q * K``, global key ``g_k = sum softmax(P w_k) P``, ``O = W_r (g_k * V) + Q``;
* ``"swiftformer"`` (Shaker et al. 2023): ``Q, K`` L2-normalised per token,
  ``alpha = normalize_i(Q w_a / sqrt(d))`` (L2 over tokens), ``g = sum alpha Q``,
  ``O = W_p (g * K) + Q``, then a final linear.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from wamlab.nn.attention import key_padding_mask
from wamlab.nn.embed import sinusoidal_positions_1d
from wamlab.nn.transformer import FeedForward, TransformerBlock

__all__ = [
    "AdditiveAttention",
    "ConvResidual",
    "ECMEncoder",
    "FastformerAttention",
    "SwiftFormerAttention",
    "masked_softmax",
]


def masked_softmax(scores: Tensor, valid: Tensor | None) -> Tensor:
    """Softmax over the last dim of ``scores [B, N]``; invalid positions get weight 0."""
    if valid is not None:
        scores = scores.masked_fill(~valid, float("-inf"))
    return torch.softmax(scores.float(), dim=-1).to(scores.dtype)


class ConvResidual(nn.Module):
    """``x + GELU(LN(W(DepthwiseConv1d_k(x))))`` over the sequence of ``x [B, N, d]``.

    Padded tokens are zeroed before the convolution, so they never leak into their
    neighbours (``valid [B, N]``, True = real token).
    """

    def __init__(self, dim: int, kernel: int = 3) -> None:
        super().__init__()
        self.conv = nn.Conv1d(dim, dim, kernel, padding=kernel // 2, groups=dim)
        self.pointwise = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: Tensor, valid: Tensor | None = None) -> Tensor:
        h = x if valid is None else x * valid.unsqueeze(-1).to(x.dtype)
        h = self.conv(h.transpose(1, 2)).transpose(1, 2)
        return x + F.gelu(self.norm(self.pointwise(h)))


class AdditiveAttention(nn.Module):
    """ECM-Net's context modelling (steps 3-5 of the module docstring): ``[B, N, d] -> [B, N, d]``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.w_a = nn.Parameter(torch.randn(dim) * dim**-0.5)
        self.proj = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)

    def global_query(self, q: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor]:
        """``(g [B, d], alpha [B, N])``: the softmax(Q w_a)-weighted sum of the queries."""
        alpha = masked_softmax((q @ self.w_a) / math.sqrt(q.shape[-1]), valid)
        return torch.einsum("bn,bnd->bd", alpha, q), alpha

    def forward(self, x: Tensor, valid: Tensor | None = None) -> Tensor:
        q, k = self.q(x), self.k(x)
        g, _ = self.global_query(q, valid)
        return q + self.norm(self.proj(g.unsqueeze(1) * k))


class SwiftFormerAttention(nn.Module):
    """SwiftFormer's efficient additive attention (L2 normalisations, no LayerNorm)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.w_a = nn.Parameter(torch.randn(dim) * dim**-0.5)
        self.proj = nn.Linear(dim, dim)
        self.final = nn.Linear(dim, dim)

    def forward(self, x: Tensor, valid: Tensor | None = None) -> Tensor:
        q = F.normalize(self.q(x), dim=-1)
        k = F.normalize(self.k(x), dim=-1)
        a = (q @ self.w_a) / math.sqrt(q.shape[-1])
        if valid is not None:
            a = a * valid.to(a.dtype)
        a = F.normalize(a, dim=-1)  # L2 over tokens
        g = torch.einsum("bn,bnd->bd", a, q)
        return self.final(self.proj(g.unsqueeze(1) * k) + q)


class FastformerAttention(nn.Module):
    """Fastformer's additive attention (global query, then global key)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.w_q = nn.Parameter(torch.randn(dim) * dim**-0.5)
        self.w_k = nn.Parameter(torch.randn(dim) * dim**-0.5)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, valid: Tensor | None = None) -> Tensor:
        q, k, v = self.q(x), self.k(x), self.v(x)
        s = math.sqrt(q.shape[-1])
        gq = torch.einsum("bn,bnd->bd", masked_softmax((q @ self.w_q) / s, valid), q)
        p = gq.unsqueeze(1) * k
        gk = torch.einsum("bn,bnd->bd", masked_softmax((p @ self.w_k) / s, valid), p)
        return self.out(gk.unsqueeze(1) * v) + q


_ATTENTION = {"ecm": AdditiveAttention, "swiftformer": SwiftFormerAttention, "fastformer": FastformerAttention}


class _LinearBlock(nn.Module):
    """conv residual -> additive attention (its output replaces the tokens) -> pre-norm FFN."""

    def __init__(self, kind: str, dim: int, ffn_ratio: float, kernel: int, ffn: bool) -> None:
        super().__init__()
        self.conv = ConvResidual(dim, kernel)
        self.attn = _ATTENTION[kind](dim)
        self.ffn_norm = nn.LayerNorm(dim) if ffn else None
        self.ffn = FeedForward(dim, ffn_ratio) if ffn else None

    def forward(self, x: Tensor, valid: Tensor | None) -> Tensor:
        x = self.attn(self.conv(x, valid), valid)
        if self.ffn is not None:
            x = x + self.ffn(self.ffn_norm(x))
        return x


class ECMEncoder(nn.Module):
    """``q(z | state, actions)``: ``(state [B, S], actions [B, N, A], is_pad [B, N]) -> (mu, logvar)``.

    Args:
        kind: ``"ecm"``, ``"softmax"``, ``"fastformer"`` or ``"swiftformer"``.
        state_dim, action_dim, dim, latent_dim: sizes.
        n_layers: blocks; n_heads / ffn_ratio for the softmax variant's transformer blocks
            (and the feed-forward between stacked linear blocks).
        max_len: longest action sequence (sizes the fixed position table).
        kernel: temporal conv kernel of the linear variants.
    """

    def __init__(self, kind: str, *, state_dim: int, action_dim: int, dim: int, latent_dim: int,
                 n_layers: int = 1, n_heads: int = 4, ffn_ratio: float = 4.0, max_len: int = 128,
                 kernel: int = 3) -> None:
        super().__init__()
        if kind not in ("softmax", *_ATTENTION):
            raise ValueError(f"ECMEncoder: kind must be one of {['softmax', *_ATTENTION]}, got {kind!r}")
        self.kind = kind
        self.state_embed = nn.Linear(state_dim, dim)
        self.action_embed = nn.Linear(action_dim, dim)
        self.register_buffer("pos", sinusoidal_positions_1d(max_len + 1, dim), persistent=False)
        if kind == "softmax":
            self.blocks = nn.ModuleList(TransformerBlock(dim, n_heads, ffn_ratio) for _ in range(n_layers))
        else:  # FFN only between stacked blocks: one block is exactly the paper's steps 2-5
            self.blocks = nn.ModuleList(_LinearBlock(kind, dim, ffn_ratio, kernel, ffn=i < n_layers - 1)
                                        for i in range(n_layers))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, 2 * latent_dim)
        nn.init.normal_(self.head.weight, std=1e-3)  # q(z) starts at the prior, as wamlab's ACT
        nn.init.zeros_(self.head.bias)

    def forward(self, state: Tensor, actions: Tensor, is_pad: Tensor | None = None) -> tuple[Tensor, Tensor]:
        b, n, _ = actions.shape
        if n + 1 > self.pos.shape[0]:
            raise ValueError(f"ECMEncoder: {n} actions exceed max_len={self.pos.shape[0] - 1}")
        x = torch.cat([self.state_embed(state).unsqueeze(1), self.action_embed(actions)], dim=1)
        x = x + self.pos[: n + 1].to(x.dtype)
        valid = None
        if is_pad is not None and bool(is_pad.any()):
            valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), ~is_pad.bool()], dim=1)
        if self.kind == "softmax":
            mask = key_padding_mask(valid) if valid is not None else None
            for blk in self.blocks:
                x = blk(x, mask=mask)
        else:
            for blk in self.blocks:
                x = blk(x, valid)
        x = self.norm(x)
        if valid is None:
            pooled = x.mean(dim=1)
        else:
            w = valid.to(x.dtype).unsqueeze(-1)
            pooled = (x * w).sum(1) / w.sum(1)
        mu, logvar = self.head(pooled).float().chunk(2, dim=-1)
        return mu, logvar
