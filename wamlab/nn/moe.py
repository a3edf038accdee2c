"""Task-routed mixture-of-experts feed-forward layer (LaST 1.0 §III-B.2).

"We replicate the standard Feed-Forward Network (FFN) in each layer threefold to
construct a task-routed Mixture-of-Experts ... the pretrained FFN is cloned into
*context*, *latent*, and *action* experts, deterministically routed to process their
corresponding tokens.  This design expands model capacity while maintaining the cost of
a single expert."

No learned router: every token carries a group id ``e`` and is processed by expert
``experts[e]`` only.  Shapes: ``x [B, N, D]``, ``groups`` integer ``[N]`` (same routing
for the whole batch) or ``[B, N]``, values in ``[0, len(experts))``; output ``[B, N, D]``.
An expert that receives no token is not run, so its parameters get no gradient.
LaST's group ids are 0/1/2 = context/latent/action (``LAST_EXPERTS``), the same ids
``wamlab.nn.attention.branch_decoupled_mask`` uses by default.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from wamlab.nn.transformer import FeedForward

__all__ = ["LAST_EXPERTS", "TaskRoutedMoE"]

LAST_EXPERTS: tuple[str, ...] = ("context", "latent", "action")


class TaskRoutedMoE(nn.Module):
    """One ``FeedForward`` per named expert; token group ``e`` goes to ``experts[e]``."""

    def __init__(
        self,
        dim: int,
        experts: Sequence[str] = LAST_EXPERTS,
        ffn_ratio: float = 4.0,
        activation: str = "gelu",
    ) -> None:
        super().__init__()
        names = tuple(experts)
        if isinstance(experts, str) or len(names) == 0:
            raise ValueError(f"experts must be a non-empty sequence of names, got {experts!r}")
        for e in names:
            if not isinstance(e, str) or e == "" or "." in e:
                raise ValueError(f"expert names must be non-empty strings without '.', got {e!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"expert names must be unique, got {names}")
        self.dim = dim
        self.expert_names = names
        self.experts = nn.ModuleDict({e: FeedForward(dim, ffn_ratio, activation) for e in names})

    def expert_index(self, name: str) -> int:
        """Group id routed to the expert called ``name``."""
        if name not in self.expert_names:
            raise ValueError(f"unknown expert {name!r}; experts are {self.expert_names}")
        return self.expert_names.index(name)

    @classmethod
    def from_dense(cls, ffn: FeedForward, experts: Sequence[str] = LAST_EXPERTS) -> TaskRoutedMoE:
        """Clone a pretrained FFN into every expert (LaST's initialisation from Qwen3)."""
        moe = cls(ffn.dim, experts, ffn.ratio, ffn.activation)
        param = next(ffn.parameters())
        moe.to(device=param.device, dtype=param.dtype)
        for e in moe.expert_names:
            moe.experts[e].load_state_dict(ffn.state_dict())
        return moe

    def forward(self, x: Tensor, groups: Tensor) -> Tensor:
        if x.ndim != 3 or x.shape[-1] != self.dim:
            raise ValueError(f"x must be [B, N, {self.dim}], got {tuple(x.shape)}")
        if groups.dtype.is_floating_point or groups.dtype == torch.bool:
            raise ValueError(f"groups must be an integer tensor, got {groups.dtype}")
        b, n, d = x.shape
        if groups.shape == (n,):
            groups = groups.unsqueeze(0).expand(b, n)
        elif groups.shape != (b, n):
            raise ValueError(
                f"groups must be [N]={n} or [B, N]=({b}, {n}), got {tuple(groups.shape)}"
            )
        flat_x = x.reshape(b * n, d)
        flat_g = groups.reshape(b * n).to(x.device)
        if flat_g.numel() > 0:
            lo, hi = int(flat_g.min()), int(flat_g.max())
            if lo < 0 or hi >= len(self.expert_names):
                raise ValueError(
                    f"groups values must lie in [0, {len(self.expert_names)}) for experts "
                    f"{self.expert_names}, got range [{lo}, {hi}]"
                )
        out = torch.zeros_like(flat_x)
        for e, name in enumerate(self.expert_names):
            idx = (flat_g == e).nonzero(as_tuple=True)[0]
            if idx.numel() == 0:
                continue
            out[idx] = self.experts[name](flat_x[idx])
        return out.reshape(b, n, d)
