"""Optimizer pieces of the training loop: AdamW parameter groups, the learning-rate
schedule, and the exponential moving average of the weights."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from wamlab.errors import CheckpointError, ConfigError

if TYPE_CHECKING:
    from wamlab.train import TrainConfig

__all__ = ["EMA", "lr_factor", "param_groups"]


def lr_factor(step: int, config: TrainConfig) -> float:
    """Multiplier of ``config.lr`` for the update at ``step`` (0-based)."""
    w = config.warmup_steps
    if step < w:
        return (step + 1) / w
    if config.schedule == "constant":
        return 1.0
    span = max(1, config.steps - w)
    progress = min(1.0, (step - w) / span)
    lo = config.min_lr_ratio
    if config.schedule == "linear":
        return lo + (1.0 - lo) * (1.0 - progress)
    return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * progress))


def param_groups(policy: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups of the trainable parameters of ``policy``: ``weight_decay`` on those
    with ``ndim >= 2``, none on biases, norms and scalars, nor on the parameters that
    ``policy.no_weight_decay()`` names, when the module has that method (an iterable of
    names as ``named_parameters`` gives them, e.g. positional embeddings)."""
    hook = getattr(policy, "no_weight_decay", None)
    skip = set(hook()) if callable(hook) else set()
    unknown = sorted(skip - {name for name, _ in policy.named_parameters()})
    if unknown:
        raise ConfigError(f"{type(policy).__name__}.no_weight_decay() names no parameter {unknown}")
    decay, no_decay = [], []
    for name, p in policy.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 and name not in skip else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


class EMA:
    """Exponential moving average of a module's weights.

    ``shadow <- decay * shadow + (1 - decay) * param`` after every optimizer step (float32
    for floating tensors); buffers (and non-float tensors) are copied. Keys are the
    module's ``state_dict`` keys (shared submodules appear under each of their names).
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = float(decay)
        self.module = module
        self.shadow = {k: v.detach().clone().float() if v.is_floating_point() else v.detach().clone()
                       for k, v in module.state_dict().items()}

    @torch.no_grad()
    def update(self) -> None:
        shadows, values = [], []
        for k, v in self.module.state_dict(keep_vars=True).items():
            if isinstance(v, nn.Parameter) and v.is_floating_point():
                shadows.append(self.shadow[k])
                values.append(v.detach().float())
            else:
                self.shadow[k].copy_(v.detach())
        if shadows:
            torch._foreach_lerp_(shadows, values, 1.0 - self.decay)

    def state_dict(self) -> dict[str, Tensor]:
        return dict(self.shadow)

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        missing = sorted(set(self.shadow) - set(state))
        if missing:
            raise CheckpointError(f"EMA state lacks keys {missing[:5]}")
        for k in self.shadow:
            self.shadow[k].copy_(state[k])

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        """Load the EMA weights into ``module`` (same architecture)."""
        sd = module.state_dict()
        module.load_state_dict({k: self.shadow[k].to(sd[k].dtype) for k in sd})
