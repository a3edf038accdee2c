"""Scaled dot-product attention, attention-probability capture, and mask builders.

Attention (Vaswani et al., 2017, Eq. 1): ``softmax(Q K^T / sqrt(Dh) + M) V`` with
``M_ij = 0`` where token i may attend token j and ``-inf`` otherwise (LaST 1.0 §III-C,
Eq. 1 uses the same convention).  Shapes: ``q [B, H, N, Dh]``, ``k, v [B, H, M, Dh]``,
boolean ``mask`` with ``True`` = may attend, given as ``[N, M]``, ``[B, N, M]`` (a head
axis is inserted) or anything broadcastable to ``[B, H, N, M]`` with 4 dims.

Fully masked rows.  A query row with no allowed key would be ``0/0`` (NaN) in a plain
softmax.  Here such rows produce an all-zero output and all-zero probabilities in both
code paths (and finite gradients), so padding queries never poison a batch.

Probability capture (FLOMO §4, Fig. 5, "share of action-query attention to each input
modality as a function of DiT layer"): ``with capture_attention(model) as rec: model(...)``
makes every attention layer inside ``model`` compute the explicit softmax and append its
probabilities ``[B, H, N, M]`` (detached) to ``rec`` in call order, tagged with the
layer's name from ``model.named_modules()``.  Outside the context the fast fused
``scaled_dot_product_attention`` path runs and nothing is stored.

Mask builders:
* ``group_mask(groups, allow)``: token i may attend j iff ``allow[groups[i], groups[j]]``.
* ``chunk_mask(n_history, n_future)``: Being-M0.7 §3.3 chunk attention mask.
* ``branch_decoupled_mask(groups)``: LaST 1.0 §III-D.3 branch-decoupled mask.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from wamlab.nn.rope import apply_rope

__all__ = [
    "Attention",
    "AttentionRecord",
    "AttentionRecorder",
    "CapturableAttention",
    "attention",
    "branch_decoupled_mask",
    "capture_attention",
    "chunk_mask",
    "chunk_mask_from_flags",
    "group_mask",
    "key_padding_mask",
]


# ----------------------------------------------------------------------------- functional


def _as_4d_mask(mask: Tensor) -> Tensor:
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be a boolean tensor (True = may attend), got {mask.dtype}")
    if mask.ndim == 2:  # [N, M]
        return mask[None, None]
    if mask.ndim == 3:  # [B, N, M]
        return mask[:, None]
    if mask.ndim == 4:
        return mask
    raise ValueError(f"mask must be [N, M], [B, N, M] or [B, H, N, M], got {tuple(mask.shape)}")


def attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    mask: Tensor | None = None,
    return_probs: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Multi-head attention: ``out [B, H, N, Dh]`` (and ``probs [B, H, N, M]`` if asked).

    Without ``return_probs`` this calls ``F.scaled_dot_product_attention``; with it, an
    explicit softmax (the two agree to float32 round-off).  Rows of ``mask`` with no
    ``True`` give zero outputs (and zero probabilities) instead of NaN.
    """
    if q.ndim != 4 or k.ndim != 4 or v.ndim != 4:
        raise ValueError(
            f"q, k, v must be [B, H, N, Dh]; got q {tuple(q.shape)}, k {tuple(k.shape)}, "
            f"v {tuple(v.shape)}"
        )
    if k.shape[:-1] != v.shape[:-1]:
        raise ValueError(
            f"k and v must agree on [B, H, M], got {tuple(k.shape)} vs {tuple(v.shape)}"
        )
    if q.shape[-1] != k.shape[-1]:
        raise ValueError(f"q and k head dims differ: {q.shape[-1]} vs {k.shape[-1]}")
    has_key = None
    if mask is not None:
        mask = _as_4d_mask(mask)
        has_key = mask.any(dim=-1, keepdim=True)  # [B|1, H|1, N, 1]
        # Let empty rows attend everything (finite softmax), then zero them below.
        mask = mask | ~has_key
    if not return_probs:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        if has_key is not None:
            out = out.masked_fill(~has_key, 0.0)
        return out
    scores = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    probs = torch.softmax(scores.float(), dim=-1).to(q.dtype)
    if has_key is not None:
        probs = probs.masked_fill(~has_key, 0.0)
    return probs @ v, probs


# ----------------------------------------------------------------------------- capture


@dataclass
class AttentionRecord:
    """One attention call: the layer's name in ``named_modules()`` and its probabilities."""

    name: str
    probs: Tensor  # [B, H, N, M], detached


class AttentionRecorder:
    """Attention probabilities recorded by ``capture_attention``, in call order.

    ``to_cpu=True`` moves each tensor to the CPU as it is recorded (saves GPU memory).
    """

    def __init__(self, to_cpu: bool = False) -> None:
        self.to_cpu = to_cpu
        self.records: list[AttentionRecord] = []

    def record(self, name: str, probs: Tensor) -> None:
        probs = probs.detach()
        if self.to_cpu:
            probs = probs.cpu()
        self.records.append(AttentionRecord(name, probs))

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.records]

    @property
    def probs(self) -> list[Tensor]:
        return [r.probs for r in self.records]

    def by_layer(self) -> dict[str, list[Tensor]]:
        """Layer name -> its probabilities, one entry per call (layers in first-call order)."""
        out: dict[str, list[Tensor]] = {}
        for r in self.records:
            out.setdefault(r.name, []).append(r.probs)
        return out

    def clear(self) -> None:
        self.records.clear()

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[AttentionRecord]:
        return iter(self.records)

    def __getitem__(self, i: int) -> AttentionRecord:
        return self.records[i]


class CapturableAttention(nn.Module):
    """Base class of every attention layer that ``capture_attention`` can record.

    Subclasses call ``self._wants_probs(return_probs)`` to decide on the explicit path and
    ``self._record(probs)`` after computing probabilities.
    """

    def __init__(self) -> None:
        super().__init__()
        self._recorder: AttentionRecorder | None = None
        self._record_name: str = ""

    def _wants_probs(self, return_probs: bool) -> bool:
        return return_probs or self._recorder is not None

    def _record(self, probs: Tensor) -> None:
        if self._recorder is not None:
            self._recorder.record(self._record_name, probs)

    def _attend(
        self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None, rope, return_probs: bool
    ) -> tuple[Tensor, Tensor | None]:
        """RoPE (if given) on q and k, then attention; probabilities when asked or recorded."""
        if rope is not None:
            cos, sin = rope
            q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if self._wants_probs(return_probs):
            out, probs = attention(q, k, v, mask, return_probs=True)
            self._record(probs)
            return out, probs
        return attention(q, k, v, mask), None


@contextmanager
def capture_attention(
    module: nn.Module,
    include: Callable[[str], bool] | None = None,
    to_cpu: bool = False,
) -> Iterator[AttentionRecorder]:
    """Record the probabilities of every attention layer inside ``module`` while active.

    ``include(name) -> bool`` optionally selects layers by name (e.g. only self-attention:
    ``lambda n: n.endswith(".attn")``).  The root module itself is named ``""``.
    Contexts may nest; each layer reports to the innermost recorder that selected it.
    """
    recorder = AttentionRecorder(to_cpu=to_cpu)
    saved: list[tuple[CapturableAttention, AttentionRecorder | None, str]] = []
    try:
        for name, sub in module.named_modules():
            if isinstance(sub, CapturableAttention) and (include is None or include(name)):
                saved.append((sub, sub._recorder, sub._record_name))
                sub._recorder, sub._record_name = recorder, name
        yield recorder
    finally:
        for sub, old_recorder, old_name in reversed(saved):
            sub._recorder, sub._record_name = old_recorder, old_name


# ----------------------------------------------------------------------------- module


class Attention(CapturableAttention):
    """Multi-head self- or cross-attention.

    ``x [B, N, dim]`` attends to itself, or to ``context [B, M, kv_dim]`` when given.
    Projections ``q: dim -> dim``, ``k, v: kv_dim -> dim``, ``proj: dim -> dim``.
    ``qk_norm`` applies an RMSNorm over each head's channels to q and k (as in Qwen3, the
    LaST backbone) before RoPE.  ``rope = (cos, sin)`` from ``MultiAxisRoPE`` rotates q and k
    (self-attention only).  ``mask`` as in ``attention``; for cross-attention a key padding
    mask ``[B, M]`` can be turned into a mask with ``key_padding_mask``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        kv_dim: int | None = None,
        qkv_bias: bool = False,
        qk_norm: bool = False,
    ) -> None:
        super().__init__()
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        if num_heads <= 0 or dim % num_heads != 0:
            raise ValueError(f"dim={dim} must be divisible by num_heads={num_heads}")
        if kv_dim is not None and kv_dim <= 0:
            raise ValueError(f"kv_dim must be positive, got {kv_dim}")
        self.dim = dim
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.kv_dim = dim if kv_dim is None else kv_dim
        self.q = nn.Linear(dim, dim, bias=qkv_bias)
        self.k = nn.Linear(self.kv_dim, dim, bias=qkv_bias)
        self.v = nn.Linear(self.kv_dim, dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        self.q_norm = nn.RMSNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()
        self.k_norm = nn.RMSNorm(self.head_dim, eps=1e-6) if qk_norm else nn.Identity()

    def _heads(self, t: Tensor) -> Tensor:  # [B, N, dim] -> [B, H, N, Dh]
        return t.unflatten(-1, (self.num_heads, self.head_dim)).transpose(1, 2)

    def forward(
        self,
        x: Tensor,
        context: Tensor | None = None,
        mask: Tensor | None = None,
        rope: tuple[Tensor, Tensor] | None = None,
        return_probs: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        if x.ndim != 3 or x.shape[-1] != self.dim:
            raise ValueError(f"x must be [B, N, {self.dim}], got {tuple(x.shape)}")
        if context is None:
            if self.kv_dim != self.dim:
                raise ValueError(
                    f"this Attention has kv_dim={self.kv_dim} != dim={self.dim}; pass context"
                )
            source = x
        else:
            if context.ndim != 3 or context.shape[-1] != self.kv_dim:
                raise ValueError(
                    f"context must be [B, M, {self.kv_dim}], got {tuple(context.shape)}"
                )
            if rope is not None:
                raise ValueError("rope is only applied in self-attention; got rope with context")
            source = context
        q = self.q_norm(self._heads(self.q(x)))
        k = self.k_norm(self._heads(self.k(source)))
        v = self._heads(self.v(source))
        out, probs = self._attend(q, k, v, mask, rope, return_probs)
        out = self.proj(out.transpose(1, 2).flatten(2))
        if return_probs:
            return out, probs
        return out


# ----------------------------------------------------------------------------- masks


def key_padding_mask(valid: Tensor) -> Tensor:
    """``valid [B, M]`` (True = real key) -> boolean mask ``[B, 1, 1, M]`` for ``attention``."""
    if valid.dtype != torch.bool or valid.ndim != 2:
        raise ValueError(
            f"valid must be a boolean [B, M] tensor, got {valid.dtype} {tuple(valid.shape)}"
        )
    return valid[:, None, None, :]


def group_mask(groups: Tensor, allow: Tensor) -> Tensor:
    """Token i may attend token j iff ``allow[groups[i], groups[j]]``.

    ``groups``: integer ``[N]`` (or ``[B, N]``) with values in ``[0, G)``; ``allow``:
    boolean ``[G, G]`` (row = query group, column = key group).  Returns ``[N, N]``
    (or ``[B, N, N]``) on ``groups``' device.
    """
    if groups.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise ValueError(f"groups must be an integer tensor, got {groups.dtype}")
    if groups.ndim not in (1, 2):
        raise ValueError(f"groups must be [N] or [B, N], got {tuple(groups.shape)}")
    if allow.dtype != torch.bool or allow.ndim != 2 or allow.shape[0] != allow.shape[1]:
        raise ValueError(
            f"allow must be a square boolean [G, G] tensor, got {allow.dtype} {tuple(allow.shape)}"
        )
    if groups.numel() > 0 and (int(groups.min()) < 0 or int(groups.max()) >= allow.shape[0]):
        raise ValueError(
            f"groups values must lie in [0, {allow.shape[0]}) (allow is "
            f"{tuple(allow.shape)}), got range [{int(groups.min())}, {int(groups.max())}]"
        )
    g = groups.long()
    allow = allow.to(groups.device)
    return allow[g.unsqueeze(-1), g.unsqueeze(-2)]


def chunk_mask_from_flags(is_future: Tensor) -> Tensor:
    """Being-M0.7 chunk mask for tokens in any order: ``is_future [N]`` or ``[B, N]`` bool.

    History (clean context) tokens attend all history tokens and no future token; future
    (noisy) tokens attend all history and all future tokens.  Use this when modalities
    are concatenated (e.g. [video history, video future, motion history, motion future]).
    """
    if is_future.dtype != torch.bool:
        raise ValueError(f"is_future must be a boolean tensor, got {is_future.dtype}")
    allow = torch.tensor([[True, False], [True, True]], device=is_future.device)
    return group_mask(is_future.long(), allow)


def chunk_mask(n_history: int, n_future: int, device: torch.device | str | None = None) -> Tensor:
    """Being-M0.7 §3.3 chunk attention mask ``[N, N]``, N = n_history + n_future.

    "Context tokens attend within the observed history but cannot access the future,
    whereas all noisy future tokens jointly attend to the full history and to one
    another."  Tokens ``[0, n_history)`` are history, the rest future.
    """
    if n_history < 0 or n_future < 0:
        raise ValueError(
            f"n_history and n_future must be non-negative, got {n_history}, {n_future}"
        )
    is_future = torch.arange(n_history + n_future, device=device) >= n_history
    return chunk_mask_from_flags(is_future)


def branch_decoupled_mask(
    groups: Tensor,
    context: int = 0,
    latent: int = 1,
    action: int = 2,
    latent_attends_action: bool = False,
) -> Tensor:
    """LaST 1.0 §III-D.3 branch-decoupled attention mask over [context, latent, action] tokens.

    The paper specifies the mask through its purpose ("formulate latent world modeling as
    a training-time regularizer ... LaST can directly output actions based on the input
    context during inference, bypassing the latent prediction", following Fast-WAM [11])
    and Fig. 2(b).  The rule implemented (query row -> allowed key groups):

    * context -> context            (context never sees the generative branches)
    * latent  -> context, latent    (+ action if ``latent_attends_action``)
    * action  -> context, action    (action tokens NEVER attend latent tokens)

    So removing every latent token leaves context and action outputs exactly unchanged,
    which is what lets inference skip the latent pathway.  ``groups`` holds the group id
    of every token (``[N]`` or ``[B, N]``); ids default to 0/1/2 = context/latent/action,
    the expert order of ``TaskRoutedMoE(experts=("context", "latent", "action"))``.
    Returns a boolean ``[N, N]`` (or ``[B, N, N]``) mask, True = may attend.
    """
    ids = (context, latent, action)
    if len(set(ids)) != 3 or min(ids) < 0:
        raise ValueError(f"context, latent, action must be distinct non-negative ids, got {ids}")
    n_groups = max(ids) + 1
    if groups.numel() > 0:
        present = set(torch.unique(groups).tolist())
        unknown = present - set(ids)
        if unknown:
            raise ValueError(
                f"groups contains ids {sorted(unknown)} that are none of "
                f"context={context}, latent={latent}, action={action}"
            )
    allow = torch.zeros(n_groups, n_groups, dtype=torch.bool, device=groups.device)
    allow[context, context] = True
    allow[latent, context] = allow[latent, latent] = True
    allow[action, context] = allow[action, action] = True
    if latent_attends_action:
        allow[latent, action] = True
    return group_mask(groups, allow)
