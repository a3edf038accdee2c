"""Feed-forward network and the pre-norm transformer block (optionally adaLN-Zero).

``TransformerBlock`` is the dense block every wamlab model stacks.  Shapes: tokens
``x [B, N, dim]``, condition ``cond [B, cond_dim]`` (e.g. the flow-time embedding),
text features ``context [B, M, context_dim]``.

Without ``cond_dim`` (standard pre-norm transformer, Vaswani et al. 2017 / GPT-2):

    x = x + SelfAttn(LN(x));  x = x + CrossAttn(LN(x), context);  x = x + FFN(LN(x))

With ``cond_dim`` (DiT §3.2 adaLN-Zero; LayerNorms without affine parameters): a
zero-initialised ``AdaLNModulation`` maps ``cond`` to (shift, scale, gate) per sub-layer,

    x = x + gate * SubLayer(LN(x) * (1 + scale) + shift)

in the chunk order (attn shift, scale, gate, [cross shift, scale, gate], ffn shift, scale,
gate).  The cross-attention is modulated too, as in Being-M0.7 §3.3 ("modulates each
modality's attention, language cross-attention, and feed-forward computation").  At
initialisation every gate is zero, so the block is the identity.
"""

from __future__ import annotations

from torch import Tensor, nn

from wamlab.nn.attention import Attention, key_padding_mask
from wamlab.nn.embed import AdaLNModulation, modulate

__all__ = ["ACTIVATIONS", "FeedForward", "TransformerBlock", "context_attention_mask"]

ACTIVATIONS = ("gelu", "gelu_tanh", "silu", "relu")


def _activation(name: str) -> nn.Module:
    if name == "gelu":
        return nn.GELU()
    if name == "gelu_tanh":
        return nn.GELU(approximate="tanh")
    if name == "silu":
        return nn.SiLU()
    if name == "relu":
        return nn.ReLU()
    raise ValueError(f"activation must be one of {ACTIVATIONS}, got {name!r}")


class FeedForward(nn.Module):
    """``Linear(dim, hidden) -> activation -> Linear(hidden, dim)``, hidden = int(dim * ratio)."""

    def __init__(self, dim: int, ratio: float = 4.0, activation: str = "gelu") -> None:
        super().__init__()
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        hidden = int(dim * ratio)
        if hidden <= 0:
            raise ValueError(f"ratio={ratio} gives a hidden width of {hidden} for dim={dim}")
        self.dim = dim
        self.ratio = ratio
        self.hidden_dim = hidden
        self.activation = activation
        self.fc1 = nn.Linear(dim, hidden)
        self.act = _activation(activation)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def context_attention_mask(context_mask: Tensor | None) -> Tensor | None:
    """Normalise a cross-attention mask: ``[B, M]`` key padding (True = real text token)
    becomes ``[B, 1, 1, M]``; 3-D ``[B, N, M]`` / 4-D masks pass through unchanged."""
    if context_mask is None or context_mask.ndim != 2:
        return context_mask
    return key_padding_mask(context_mask)


def _pre_norm(
    norm: nn.Module, x: Tensor, mod: tuple[Tensor, ...] | None
) -> tuple[Tensor, Tensor | None]:
    """LayerNorm, then adaLN ``modulate`` with (shift, scale) if given; returns (h, gate)."""
    h = norm(x)
    if mod is None:
        return h, None
    shift, scale, gate = mod
    return modulate(h, shift, scale), gate


def _residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    """``x + y`` or, with adaLN-Zero, ``x + gate [B, D] * y``."""
    return x + y if gate is None else x + gate.unsqueeze(1) * y


class TransformerBlock(nn.Module):
    """Pre-norm block: self-attention (+RoPE, mask), optional cross-attention, FFN.

    ``forward(x [B, N, dim], cond=None, mask=None, rope=None, context=None,
    context_mask=None, return_probs=False)`` returns ``x`` of the same shape, or
    ``(x, {"self": probs [B, H, N, N], "cross": probs [B, H, N, M] | None})``.

    * ``cond [B, cond_dim]`` is required iff the block was built with ``cond_dim``.
    * ``context [B, M, context_dim]`` is required iff the block was built with
      ``context_dim``; ``context_mask`` is a key padding mask ``[B, M]`` or a full
      ``[B, N, M]`` / ``[B, H, N, M]`` boolean mask (True = may attend).
    * ``mask`` (self-attention) and ``rope`` as in ``wamlab.nn.attention.Attention``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        ffn_ratio: float = 4.0,
        cond_dim: int | None = None,
        context_dim: int | None = None,
        qk_norm: bool = False,
        activation: str = "gelu",
        qkv_bias: bool = False,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.num_heads = num_heads
        self.ffn_ratio = ffn_ratio
        self.cond_dim = cond_dim
        self.context_dim = context_dim
        self.qk_norm = qk_norm
        self.activation = activation
        self.qkv_bias = qkv_bias
        affine = cond_dim is None
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=affine)
        self.attn = Attention(dim, num_heads, qkv_bias=qkv_bias, qk_norm=qk_norm)
        self.norm_cross: nn.LayerNorm | None = None
        self.cross_attn: Attention | None = None
        if context_dim is not None:
            self.norm_cross = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=affine)
            self.cross_attn = Attention(
                dim, num_heads, kv_dim=context_dim, qkv_bias=qkv_bias, qk_norm=qk_norm
            )
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=affine)
        self.ffn = FeedForward(dim, ffn_ratio, activation)
        self.adaLN: AdaLNModulation | None = None
        if cond_dim is not None:
            self.adaLN = AdaLNModulation(cond_dim, dim, 9 if context_dim is not None else 6)

    def forward(
        self,
        x: Tensor,
        cond: Tensor | None = None,
        mask: Tensor | None = None,
        rope: tuple[Tensor, Tensor] | None = None,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        return_probs: bool = False,
    ) -> Tensor | tuple[Tensor, dict[str, Tensor | None]]:
        if (cond is None) != (self.adaLN is None):
            raise ValueError(
                "cond must be given iff the block was built with cond_dim "
                f"(cond_dim={self.cond_dim}, cond {'missing' if cond is None else 'given'})"
            )
        if (context is None) != (self.cross_attn is None):
            raise ValueError(
                "context must be given iff the block was built with context_dim "
                f"(context_dim={self.context_dim}, context "
                f"{'missing' if context is None else 'given'})"
            )
        if context_mask is not None and context is None:
            raise ValueError("context_mask was given without context")
        probs: dict[str, Tensor | None] = {"self": None, "cross": None}
        attn_mod = cross_mod = ffn_mod = None
        if self.adaLN is not None:
            chunks = self.adaLN(cond)
            attn_mod, ffn_mod = chunks[0:3], chunks[-3:]
            if self.cross_attn is not None:
                cross_mod = chunks[3:6]

        h, gate = _pre_norm(self.norm1, x, attn_mod)
        y = self.attn(h, mask=mask, rope=rope, return_probs=return_probs)
        if return_probs:
            y, probs["self"] = y
        x = _residual(x, y, gate)

        if self.cross_attn is not None:
            assert self.norm_cross is not None
            h, gate = _pre_norm(self.norm_cross, x, cross_mod)
            cmask = context_attention_mask(context_mask)
            y = self.cross_attn(h, context, mask=cmask, return_probs=return_probs)
            if return_probs:
                y, probs["cross"] = y
            x = _residual(x, y, gate)

        h, gate = _pre_norm(self.norm2, x, ffn_mod)
        x = _residual(x, self.ffn(h), gate)
        if return_probs:
            return x, probs
        return x
