"""The policy layer every model shares: batch helpers and the losses several models use.

Read top to bottom:

1. **Observations** (LeRobot keys, ``wamlab.keys``): :func:`obs_history` reads a key as a
   history ``[B, T, ...]`` (oldest first, the first frame repeated in front at an episode
   start), :func:`current_frame` its last frame, :func:`task_list` the instruction(s) as
   one string per sample, :func:`batch_size` the B of an observation.
2. **Action targets**: :func:`action_target` reads ``action [B, H, A]`` and
   ``action_is_pad [B, H]`` with their shapes checked against the config;
   :func:`fill_padded_actions` replaces the padded steps by the last valid action, so what
   a dataset writes past an episode's end reaches neither a flow model's input nor its loss.
3. **Losses**: :func:`masked_regression_loss` (L1 / MSE over the unpadded chunk steps,
   BC, ACT, BeT, MIMO) and :func:`gaussian_kl` (the CVAE's ``KL(q(z) || N(0, I))``, ACT,
   MIMO). Flow-matching losses live with the flow convention in :mod:`wamlab.nn.flow`.

Where a policy lives (its device) is :attr:`wamlab.policy.Policy.device`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from wamlab import keys
from wamlab.policy import PolicyConfig

__all__ = [
    "action_target",
    "batch_size",
    "current_frame",
    "fill_padded_actions",
    "gaussian_kl",
    "masked_regression_loss",
    "obs_history",
    "task_list",
]


# ----------------------------------------------------------------------------------
# observations


def obs_history(x: Tensor, ndim: int, n: int | None = None, *, pad: bool = True) -> Tensor:
    """An observation as a history ``[B, T, *shape]`` (``ndim = len(shape)``).

    ``x`` is ``[B, *shape]`` (one frame) or ``[B, K, *shape]`` (a window, oldest first).
    With ``n``: the last ``n`` frames; when the window is shorter and ``pad`` is set, its
    first frame is repeated in front (the LeRobot convention at an episode start), else
    the available frames are returned. ``n = 1`` gives the current frame as ``[B, 1, ...]``.
    """
    if x.ndim == ndim + 1:
        x = x.unsqueeze(1)
    elif x.ndim != ndim + 2:
        raise ValueError(f"expected [B, *{ndim}-d] or [B, T, *{ndim}-d], got shape {tuple(x.shape)}")
    if n is None:
        return x
    if x.shape[1] >= n:
        return x[:, x.shape[1] - n:]
    if not pad:
        return x
    front = x[:, :1].expand(-1, n - x.shape[1], *x.shape[2:])
    return torch.cat([front, x], dim=1)


def current_frame(x: Tensor, ndim: int) -> Tensor:
    """The current (last) frame ``[B, *shape]`` of ``[B, *shape]`` or ``[B, T, *shape]``."""
    return obs_history(x, ndim, 1)[:, -1]


def task_list(task: Any, batch: int) -> list[str]:
    """The ``task`` key as one instruction per sample: a single string is repeated
    ``batch`` times, a sequence is returned as a list."""
    return [task] * batch if isinstance(task, str) else list(task)


def batch_size(obs: Mapping[str, Any], config: PolicyConfig) -> int:
    """B of an observation: from ``observation.state``, else the first camera's images
    (every config has one of them)."""
    key = keys.OBS_STATE if config.state_dim > 0 else keys.image_key(config.cameras[0])
    return int(obs[key].shape[0])


# ----------------------------------------------------------------------------------
# action targets


def action_target(batch: Mapping[str, Any], config: PolicyConfig, device: torch.device,
                  who: str) -> tuple[Tensor, Tensor | None]:
    """``(action [B, H, A] float32, action_is_pad [B, H] bool | None)`` on ``device``,
    with the chunk shape checked against the config (the error names the key)."""
    target = batch[keys.ACTION].to(device=device, dtype=torch.float32)
    want = (config.chunk_size, config.action_dim)
    if target.ndim != 3 or tuple(target.shape[1:]) != want:
        raise ValueError(f"{who}: {keys.ACTION} must be [B, {want[0]}, {want[1]}], got {tuple(target.shape)}")
    pad = batch.get(keys.pad_key(keys.ACTION))
    if pad is not None:
        pad = pad.to(device=device, dtype=torch.bool)
        if tuple(pad.shape) != tuple(target.shape[:2]):
            raise ValueError(f"{who}: {keys.pad_key(keys.ACTION)} must be [B, {want[0]}], got {tuple(pad.shape)}")
    return target, pad


def fill_padded_actions(actions: Tensor, is_pad: Tensor | None) -> Tensor:
    """Replace padded chunk steps by the last valid action before them.

    ``actions [B, H, A]``, ``is_pad [B, H]`` (True = outside the episode). Steps before
    the first valid one take the first valid action; a chunk with no valid step becomes
    zeros. The result depends only on the valid steps, so whatever a dataset writes past
    an episode's end cannot change a flow model's input or loss.
    """
    if is_pad is None or not bool(is_pad.any()):
        return actions
    valid = ~is_pad.bool()
    h = actions.shape[1]
    steps = torch.arange(h, device=actions.device).expand_as(valid)
    last = torch.where(valid, steps, torch.full_like(steps, -1)).cummax(dim=1).values  # last valid <= t
    first = torch.where(valid, steps, torch.full_like(steps, h)).min(dim=1, keepdim=True).values
    src = torch.where(last >= 0, last, first.expand_as(last)).clamp(max=h - 1)
    out = actions.gather(1, src.unsqueeze(-1).expand_as(actions))
    any_valid = valid.any(dim=1).view(-1, 1, 1)
    return torch.where(any_valid, out, torch.zeros_like(out))


# ----------------------------------------------------------------------------------
# losses


def masked_regression_loss(pred: Tensor, target: Tensor, is_pad: Tensor | None, kind: str) -> Tensor:
    """Mean L1 / squared error over the unpadded chunk positions.

    ``pred``, ``target``: ``[B, H, A]``; ``is_pad``: ``[B, H]`` bool (True = outside the
    episode, ignored) or None; ``kind``: ``"l1"`` or ``"mse"``. Returns 0 (with a
    gradient) if every position is padded.
    """
    err = (pred - target).abs() if kind == "l1" else (pred - target).square()
    if is_pad is None:
        return err.mean()
    valid = (~is_pad.bool()).unsqueeze(-1).to(err.dtype)  # [B, H, 1]
    denom = valid.sum() * err.shape[-1]
    return (err * valid).sum() / denom.clamp_min(1.0)


def gaussian_kl(mu: Tensor, logvar: Tensor) -> Tensor:
    """``KL(N(mu, exp(logvar)) || N(0, I))`` summed over the last dim, averaged over the batch."""
    return (-0.5 * (1.0 + logvar - mu.square() - logvar.exp())).sum(-1).mean()
