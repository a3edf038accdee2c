"""Mixture-of-Transformers block: per-modality weights, one shared attention.

Being-M0.7 §3.3 "Video-Motion Mixture of Transformers" (after Liang et al., MoT, 2024):
"latent visual and motion tokens use separate layer normalizations, query/key/value and
output projections, and feed-forward networks.  Their projected queries, keys, and values
are then combined in a shared attention operation ... Both streams additionally
cross-attend to the instruction features.  A sinusoidal embedding of the flow timestep
modulates each modality's attention, language cross-attention, and feed-forward
computation through modality-specific adaptive layer normalization."  Appendix A.1 uses
FFN ratios 6 (visual) and 2 (motion).

Shapes: ``xs = {modality: [B, N_m, dim]}``.  The shared attention runs over the
concatenation of the *present* modalities' tokens, in the order of ``modalities``
(``N = sum N_m``); ``mask`` (``[N, N]``, ``[B, N, N]`` or ``[B, H, N, N]``, True = may
attend) and ``rope`` (``(cos, sin)``, ``[N, Dh/2]`` or ``[B, N, Dh/2]``) refer to that
concatenation.  A modality that is missing from ``xs`` (or has ``N_m = 0``) simply does
not take part: this is how video-only and motion-only samples run through the same
block.  Per modality, the computation is exactly ``TransformerBlock``'s with that
modality's weights; ``MoTBlock.from_dense`` copies a dense block into every modality,
after which the MoT block reproduces the dense block on the concatenated sequence.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from wamlab.nn.attention import Attention, CapturableAttention
from wamlab.nn.embed import AdaLNModulation
from wamlab.nn.transformer import (
    FeedForward,
    TransformerBlock,
    _pre_norm,
    _residual,
    context_attention_mask,
)

__all__ = ["MoTAttention", "MoTBlock"]


def _check_modalities(modalities: Sequence[str]) -> tuple[str, ...]:
    mods = tuple(modalities)
    if isinstance(modalities, str) or len(mods) == 0:
        raise ValueError(f"modalities must be a non-empty sequence of names, got {modalities!r}")
    for m in mods:
        if not isinstance(m, str) or m == "" or "." in m:
            raise ValueError(f"modality names must be non-empty strings without '.', got {m!r}")
    if len(set(mods)) != len(mods):
        raise ValueError(f"modalities must be unique, got {mods}")
    return mods


class MoTAttention(CapturableAttention):
    """Shared multi-head attention with per-modality q/k/v/output projections (and qk-norms).

    ``forward(hs, mask, rope, return_probs)`` takes ``hs = {m: [B, N_m, dim]}`` for the
    present modalities *in block order*, and returns ``({m: [B, N_m, dim]}, probs | None)``
    where ``probs`` is ``[B, H, N, N]`` over the concatenated sequence.  It is recorded by
    ``capture_attention`` like ``Attention``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        modalities: Sequence[str],
        qkv_bias: bool = False,
        qk_norm: bool = False,
    ) -> None:
        super().__init__()
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        if num_heads <= 0 or dim % num_heads != 0:
            raise ValueError(f"dim={dim} must be divisible by num_heads={num_heads}")
        self.modalities = _check_modalities(modalities)
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads

        def per_modality(make) -> nn.ModuleDict:
            return nn.ModuleDict({m: make() for m in self.modalities})

        self.q = per_modality(lambda: nn.Linear(dim, dim, bias=qkv_bias))
        self.k = per_modality(lambda: nn.Linear(dim, dim, bias=qkv_bias))
        self.v = per_modality(lambda: nn.Linear(dim, dim, bias=qkv_bias))
        self.proj = per_modality(lambda: nn.Linear(dim, dim))
        norm = (lambda: nn.RMSNorm(self.head_dim, eps=1e-6)) if qk_norm else nn.Identity
        self.q_norm = per_modality(norm)
        self.k_norm = per_modality(norm)

    def _heads(self, t: Tensor) -> Tensor:  # [B, N, dim] -> [B, H, N, Dh]
        return t.unflatten(-1, (self.num_heads, self.head_dim)).transpose(1, 2)

    def forward(
        self,
        hs: Mapping[str, Tensor],
        mask: Tensor | None = None,
        rope: tuple[Tensor, Tensor] | None = None,
        return_probs: bool = False,
    ) -> tuple[dict[str, Tensor], Tensor | None]:
        names = list(hs)
        qs, ks, vs = [], [], []
        for m in names:
            h = hs[m]
            qs.append(self.q_norm[m](self._heads(self.q[m](h))))
            ks.append(self.k_norm[m](self._heads(self.k[m](h))))
            vs.append(self._heads(self.v[m](h)))
        q, k, v = torch.cat(qs, dim=2), torch.cat(ks, dim=2), torch.cat(vs, dim=2)
        out, probs = self._attend(q, k, v, mask, rope, return_probs)
        out = out.transpose(1, 2).flatten(2)  # [B, N, dim]
        sizes = [hs[m].shape[1] for m in names]
        outs = {m: self.proj[m](o) for m, o in zip(names, out.split(sizes, dim=1))}
        return outs, probs


def _slice_query_rows(mask: Tensor | None, start: int, end: int, n_total: int) -> Tensor | None:
    """Rows ``[start, end)`` of a per-query cross-attention mask (key padding masks pass)."""
    if mask is None or mask.ndim == 2:
        return mask
    if mask.ndim not in (3, 4):
        raise ValueError(
            f"context_mask must be [B, M], [B, N, M] or [B, H, N, M], got {tuple(mask.shape)}"
        )
    rows = mask.shape[-2]
    if rows == 1:
        return mask
    if rows != n_total:
        raise ValueError(
            f"context_mask has {rows} query rows but the present modalities have {n_total} tokens"
        )
    return mask[..., start:end, :]


class MoTBlock(nn.Module):
    """Mixture-of-Transformers block (Being-M0.7 §3.3) over named modalities.

    Per modality ``m``: ``norm1[m]``, ``attn.{q,k,v,proj}[m]``, optional
    ``norm_cross[m]`` / ``cross_attn[m]`` (its own projections of the text features),
    ``norm2[m]``, ``ffn[m]`` (ratio ``ffn_ratio[m]`` if a mapping) and ``adaLN[m]`` (when
    ``cond_dim`` is given).  One attention is shared by all present tokens.

    ``forward(xs, cond=None, mask=None, rope=None, context=None, context_mask=None,
    return_probs=False)`` returns ``{m: [B, N_m, dim]}`` with the keys of ``xs``, or
    ``(outs, {"self": [B, H, N, N], "cross": {m: [B, H, N_m, M]} | None})``.

    * ``cond``: ``[B, cond_dim]`` shared by every modality, or ``{m: [B, cond_dim]}``.
    * ``context [B, M, context_dim]`` with ``context_mask`` as a key padding mask
      ``[B, M]`` or a per-query mask over the concatenated queries ``[B, N, M]``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        modalities: Sequence[str],
        ffn_ratio: float | Mapping[str, float] = 4.0,
        cond_dim: int | None = None,
        context_dim: int | None = None,
        qk_norm: bool = False,
        activation: str = "gelu",
        qkv_bias: bool = False,
    ) -> None:
        super().__init__()
        self.modalities = _check_modalities(modalities)
        if isinstance(ffn_ratio, Mapping):
            unknown = set(ffn_ratio) - set(self.modalities)
            missing = set(self.modalities) - set(ffn_ratio)
            if unknown or missing:
                raise ValueError(
                    f"ffn_ratio must have one entry per modality {self.modalities}: "
                    f"unknown keys {sorted(unknown)}, missing keys {sorted(missing)}"
                )
            ratios = {m: float(ffn_ratio[m]) for m in self.modalities}
        else:
            ratios = {m: float(ffn_ratio) for m in self.modalities}
        self.ffn_ratio = ratios
        self.dim = dim
        self.num_heads = num_heads
        self.cond_dim = cond_dim
        self.context_dim = context_dim
        self.qk_norm = qk_norm
        self.activation = activation
        self.qkv_bias = qkv_bias
        affine = cond_dim is None

        def per_modality(make) -> nn.ModuleDict:
            return nn.ModuleDict({m: make(m) for m in self.modalities})

        def layer_norm(_m: str) -> nn.LayerNorm:
            return nn.LayerNorm(dim, eps=1e-6, elementwise_affine=affine)

        self.norm1 = per_modality(layer_norm)
        self.attn = MoTAttention(dim, num_heads, self.modalities, qkv_bias, qk_norm)
        self.norm_cross: nn.ModuleDict | None = None
        self.cross_attn: nn.ModuleDict | None = None
        if context_dim is not None:
            self.norm_cross = per_modality(layer_norm)
            self.cross_attn = per_modality(
                lambda _m: Attention(dim, num_heads, context_dim, qkv_bias, qk_norm)
            )
        self.norm2 = per_modality(layer_norm)
        self.ffn = per_modality(lambda m: FeedForward(dim, ratios[m], activation))
        self.adaLN: nn.ModuleDict | None = None
        if cond_dim is not None:
            n_chunks = 9 if context_dim is not None else 6
            self.adaLN = per_modality(lambda _m: AdaLNModulation(cond_dim, dim, n_chunks))

    # ------------------------------------------------------------------ dense <-> MoT

    @classmethod
    def from_dense(cls, block: TransformerBlock, modalities: Sequence[str]) -> MoTBlock:
        """A MoT block whose every modality starts with a copy of ``block``'s weights."""
        mot = cls(
            block.dim,
            block.num_heads,
            modalities,
            ffn_ratio=block.ffn_ratio,
            cond_dim=block.cond_dim,
            context_dim=block.context_dim,
            qk_norm=block.qk_norm,
            activation=block.activation,
            qkv_bias=block.qkv_bias,
        )
        param = next(block.parameters())
        mot.to(device=param.device, dtype=param.dtype)
        return mot.load_dense_(block)

    @torch.no_grad()
    def load_dense_(
        self, block: TransformerBlock, modalities: Sequence[str] | None = None
    ) -> MoTBlock:
        """Copy a dense block's weights into ``modalities`` (default: all), in place."""
        targets = self.modalities if modalities is None else tuple(modalities)
        unknown = set(targets) - set(self.modalities)
        if unknown:
            raise ValueError(f"unknown modalities {sorted(unknown)}; block has {self.modalities}")
        if block.dim != self.dim or block.num_heads != self.num_heads:
            raise ValueError(
                f"block has dim={block.dim}, num_heads={block.num_heads}; "
                f"MoT has dim={self.dim}, num_heads={self.num_heads}"
            )
        if (block.cond_dim, block.context_dim) != (self.cond_dim, self.context_dim):
            raise ValueError(
                f"block has cond_dim={block.cond_dim}, context_dim={block.context_dim}; MoT has "
                f"cond_dim={self.cond_dim}, context_dim={self.context_dim}"
            )
        for m in targets:
            if self.ffn[m].hidden_dim != block.ffn.hidden_dim:
                raise ValueError(
                    f"modality {m!r} has FFN width {self.ffn[m].hidden_dim} but the dense block "
                    f"has {block.ffn.hidden_dim}"
                )
            self.norm1[m].load_state_dict(block.norm1.state_dict())
            for name in ("q", "k", "v", "proj", "q_norm", "k_norm"):
                getattr(self.attn, name)[m].load_state_dict(getattr(block.attn, name).state_dict())
            if self.cross_attn is not None:
                assert self.norm_cross is not None and block.norm_cross is not None
                assert block.cross_attn is not None
                self.norm_cross[m].load_state_dict(block.norm_cross.state_dict())
                self.cross_attn[m].load_state_dict(block.cross_attn.state_dict())
            self.norm2[m].load_state_dict(block.norm2.state_dict())
            self.ffn[m].load_state_dict(block.ffn.state_dict())
            if self.adaLN is not None:
                assert block.adaLN is not None
                self.adaLN[m].load_state_dict(block.adaLN.state_dict())
        return self

    # ------------------------------------------------------------------ forward

    def forward(
        self,
        xs: Mapping[str, Tensor],
        cond: Tensor | Mapping[str, Tensor] | None = None,
        mask: Tensor | None = None,
        rope: tuple[Tensor, Tensor] | None = None,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        return_probs: bool = False,
    ) -> dict[str, Tensor] | tuple[dict[str, Tensor], dict]:
        unknown = set(xs) - set(self.modalities)
        if unknown:
            raise ValueError(
                f"unknown modality keys {sorted(unknown)}; this block has {self.modalities}"
            )
        present = [m for m in self.modalities if m in xs and xs[m].shape[1] > 0]
        batch = None
        for m in xs:
            x = xs[m]
            if x.ndim != 3 or x.shape[-1] != self.dim:
                raise ValueError(f"xs[{m!r}] must be [B, N, {self.dim}], got {tuple(x.shape)}")
            if batch is not None and x.shape[0] != batch:
                raise ValueError(
                    f"batch sizes differ across modalities: xs[{m!r}] has {x.shape[0]}, expected {batch}"
                )
            batch = x.shape[0]
        if (cond is None) != (self.adaLN is None):
            raise ValueError(
                f"cond must be given iff the block was built with cond_dim (cond_dim={self.cond_dim})"
            )
        if (context is None) != (self.cross_attn is None):
            raise ValueError(
                "context must be given iff the block was built with context_dim "
                f"(context_dim={self.context_dim})"
            )
        if context_mask is not None and context is None:
            raise ValueError("context_mask was given without context")
        if isinstance(cond, Mapping) and set(cond) - set(self.modalities):
            raise ValueError(
                f"unknown modality keys {sorted(set(cond) - set(self.modalities))} in cond; "
                f"this block has {self.modalities}"
            )

        outs: dict[str, Tensor] = dict(xs)  # empty modalities pass through unchanged
        probs: dict = {"self": None, "cross": {} if self.cross_attn is not None else None}
        if not present:
            return (outs, probs) if return_probs else outs

        sizes = [xs[m].shape[1] for m in present]
        n_total = sum(sizes)
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        if mask is not None and (mask.shape[-1] != n_total or mask.shape[-2] not in (1, n_total)):
            raise ValueError(
                f"mask must cover the {n_total} tokens of the present modalities {present} "
                f"(concatenated in block order), got shape {tuple(mask.shape)}"
            )

        # adaLN chunks per modality: attn (0:3), [cross (3:6)], ffn (-3:)
        attn_mod: dict[str, tuple[Tensor, ...] | None] = dict.fromkeys(present)
        cross_mod: dict[str, tuple[Tensor, ...] | None] = dict.fromkeys(present)
        ffn_mod: dict[str, tuple[Tensor, ...] | None] = dict.fromkeys(present)
        if self.adaLN is not None:
            for m in present:
                if isinstance(cond, Mapping):
                    if m not in cond:
                        raise ValueError(f"cond is a mapping but has no entry for modality {m!r}")
                    c = cond[m]
                else:
                    c = cond
                chunks = self.adaLN[m](c)
                attn_mod[m], ffn_mod[m] = chunks[0:3], chunks[-3:]
                if self.cross_attn is not None:
                    cross_mod[m] = chunks[3:6]

        # shared self-attention over the concatenation of present modalities
        hs, gates = {}, {}
        for m in present:
            hs[m], gates[m] = _pre_norm(self.norm1[m], xs[m], attn_mod[m])
        ys, probs["self"] = self.attn(hs, mask=mask, rope=rope, return_probs=return_probs)
        x = {m: _residual(xs[m], ys[m], gates[m]) for m in present}

        # per-modality cross-attention to the text features
        if self.cross_attn is not None:
            assert self.norm_cross is not None
            cmask = context_attention_mask(context_mask)
            for m, start, size in zip(present, starts, sizes):
                h, gate = _pre_norm(self.norm_cross[m], x[m], cross_mod[m])
                mask_m = _slice_query_rows(cmask, start, start + size, n_total)
                y = self.cross_attn[m](h, context, mask=mask_m, return_probs=return_probs)
                if return_probs:
                    y, probs["cross"][m] = y
                x[m] = _residual(x[m], y, gate)

        # per-modality feed-forward
        for m in present:
            h, gate = _pre_norm(self.norm2[m], x[m], ffn_mod[m])
            outs[m] = _residual(x[m], self.ffn[m](h), gate)
        return (outs, probs) if return_probs else outs
