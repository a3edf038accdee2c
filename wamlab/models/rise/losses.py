"""RISE training objectives (Sec. IV-B, Eq. 13-22), as plain functions of tensors.

Shapes: ``B`` samples, ``M`` experts. Per-expert losses ``L [B, M]`` come from
:func:`per_expert_losses`; responsibilities, gates and pseudo-responsibilities are
``[B, M]`` rows on the simplex.

* Eq. 13 :func:`per_expert_losses`: ``L_t^(i) = E_{tau, eps} ||v_hat^(i) - (u - eps)||^2``.
  RISE writes the pi0 convention (``tau' = 1`` data, velocity ``u - eps``); wamlab's
  convention (``tau = 1 - tau'``, velocity ``eps - u``, :mod:`wamlab.nn.flow`) has the
  same squared error, so the loss is computed on wamlab's velocity unchanged. The norm
  is the per-element mean over the valid chunk steps (:func:`wamlab.nn.flow.flow_loss`),
  i.e. the paper's squared norm divided by the constant ``H * A``: ``beta`` is in those
  units.
* Eq. 14 :func:`responsibilities`: ``r = sparsemax(-L / beta)`` with the gradient stopped
  (``L`` is detached), as the paper prescribes for Eq. 15-16.
* Eq. 15 :func:`expert_loss`: ``sum_i r^(i) L^(i)`` (batch mean); also Eq. 18 with
  ``r~`` in place of ``r``.
* Eq. 16 :func:`meta_loss`: ``CE(r, g) = -sum_i r^(i) log g^(i)``; also Eq. 19.
* Eq. 17 :func:`energy_pseudo_responsibility`: ``r~ = softmax(alpha [e_lower, e_upper])``
  with ``e_part = ||a_part - mu_part||_2 / sigma_part``, averaged over the chunk's valid
  steps. The action is the VLA action of Eq. 5: upper-body joint targets + hand closures
  (``a^upper``) and the locomotion command (vx, vy, yaw rate), which the sim's whole-body
  controller turns into the lower-body targets (Eq. 6). Leg targets are not recorded, so
  the command stands in for ``a^lower``. The paper's ``||a^lower - mu^lower||`` on leg
  targets measures gait activity (walking legs swing about the standing pose, their
  dataset mean); the command's analogue is its distance from the standing (zero)
  command, ``mu^lower = 0`` (``"zero"``; the command's own dataset mean would sit between
  walking and standing and make both look equally energetic). For the upper body the
  paper's intent is upper-body *activity* ("increases r~(1) when upper-body activity
  dominates, e.g. grasping"); wamlab's expert holds distinct static arm poses for long
  stretches (ready posture while walking, the carry posture), so the distance from the
  dataset-mean pose says little about activity, and the default centre is the chunk's
  first action (``"chunk_start"``: arm motion within the chunk). ``"mean"`` for either
  part is the paper's literal dataset mean. ``sigma_part`` is the RMS of the distance
  over the dataset's chunks, so each energy has RMS 1.
* Eq. 20 :func:`align_loss`: ``KL(r~ || r)``, here with the gradient *through* ``r`` (it
  is the only term that lets the warm-up shape the error-derived responsibilities);
  ``r`` is floored at ``eps`` (sparsemax gives exact zeros) and renormalised. Where
  sparsemax saturates (one expert gets everything) its Jacobian is zero, so the term
  is then a constant.
* Eq. 21 / 22: :func:`rise_objective` combines them for the warm-up or the main phase.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from wamlab.nn.flow import flow_loss
from wamlab.nn.sparsemax import sparsemax_with_temperature

__all__ = [
    "EnergyStats",
    "fit_energy_stats",
    "align_loss",
    "chunk_energy",
    "energy_pseudo_responsibility",
    "expert_loss",
    "meta_loss",
    "per_expert_losses",
    "responsibilities",
    "rise_objective",
]


def per_expert_losses(preds: Sequence[Tensor] | Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Eq. 13 for one (tau, eps) draw: ``[B, M]`` per-sample flow losses of each expert.

    Args:
        preds: M velocity predictions ``[B, H, A]`` (a sequence or ``[M, B, H, A]``).
        target: the target velocity ``[B, H, A]`` (wamlab's ``eps - x0``).
        valid: ``[B, H]`` True on the chunk steps inside the episode (None: all).
    """
    return torch.stack([flow_loss(p, target, valid, reduction="per_sample") for p in preds], dim=-1)


def responsibilities(losses: Tensor, beta: float) -> Tensor:
    """Eq. 14: ``r = sparsemax(-L / beta)`` over the expert dim, with no gradient to ``L``."""
    return sparsemax_with_temperature(-losses.detach(), beta, dim=-1)


def expert_loss(weights: Tensor, losses: Tensor) -> Tensor:
    """Eq. 15 (and 18): ``mean_b sum_i w_b^(i) L_b^(i)``; ``weights`` are used as given."""
    return (weights * losses).sum(dim=-1).mean()


def meta_loss(weights: Tensor, log_gate: Tensor) -> Tensor:
    """Eq. 16 (and 19): ``mean_b CE(w_b, g_b) = -mean_b sum_i w_b^(i) log g_b^(i)``."""
    return -(weights * log_gate).sum(dim=-1).mean()


def align_loss(pseudo: Tensor, resp: Tensor, eps: float = 1e-4) -> Tensor:
    """Eq. 20: ``mean_b KL(r~_b || r_b)``; ``r`` floored at ``eps`` and renormalised."""
    r = (resp.clamp_min(eps)) / (resp.clamp_min(eps)).sum(dim=-1, keepdim=True)
    p = pseudo
    kl = torch.where(p > 0, p * (torch.log(p.clamp_min(1e-30)) - torch.log(r)), torch.zeros_like(p))
    return kl.sum(dim=-1).mean()


@dataclass
class EnergyStats:
    """Dataset-level centres and scales of Eq. 17 (in the space the model sees).

    ``upper_from_chunk_start``: the upper-body centre is each chunk's first action
    (``mu_upper`` unused) instead of ``mu_upper``."""

    mu_upper: Tensor  # [A_upper]
    mu_lower: Tensor  # [A_lower]
    sigma_upper: float | Tensor
    sigma_lower: float | Tensor
    upper_from_chunk_start: bool = False


def chunk_energy(actions: Tensor, valid: Tensor | None, center: Tensor, sigma: float | Tensor) -> Tensor:
    """``[B]``: mean over the valid chunk steps of ``||a_t - center||_2 / sigma``.

    ``actions [B, H, D]`` (one body part), ``center`` ``[D]`` or ``[B, 1, D]``,
    ``valid [B, H]``; a chunk with no valid step scores 0.
    """
    e = (actions - center).norm(dim=-1) / sigma  # [B, H]
    if valid is None:
        return e.mean(dim=-1)
    w = valid.to(e.dtype)
    return (e * w).sum(-1) / w.sum(-1).clamp_min(1.0)


def fit_energy_stats(chunks: Tensor, valid: Tensor | None, upper: slice, lower: slice, *,
                     upper_center: str = "chunk_start", lower_center: str = "zero",
                     rest: Tensor | None = None) -> EnergyStats:
    """Eq. 17's centres and RMS scales from the dataset's action chunks ``[N, H, A]``.

    ``upper_center`` / ``lower_center``: ``"mean"`` (dataset mean of the frames' actions,
    ``chunks[:, 0]``), ``"chunk_start"`` (upper only: each chunk's first action) or
    ``"zero"`` (lower only: ``rest``, the standing action in model space; default zeros).
    """
    a = chunks.float()
    w = torch.ones(a.shape[:2], dtype=a.dtype, device=a.device) if valid is None else valid.to(a.dtype)
    if float(w.sum()) == 0:
        raise ValueError("fit_energy_stats: no valid action")
    up, lo = a[..., upper], a[..., lower]
    if upper_center == "mean":
        mu_up = up[:, 0].mean(0)
        c_up = mu_up
    elif upper_center == "chunk_start":
        mu_up = torch.zeros(up.shape[-1], dtype=a.dtype, device=a.device)
        c_up = up[:, :1]
    else:
        raise ValueError(f"upper_center must be 'mean' or 'chunk_start', got {upper_center!r}")
    if lower_center == "mean":
        mu_lo = lo[:, 0].mean(0)
    elif lower_center == "zero":
        mu_lo = (torch.zeros(lo.shape[-1]) if rest is None else torch.as_tensor(rest).float().reshape(-1)[lower])
        mu_lo = mu_lo.to(a.device, a.dtype)
    else:
        raise ValueError(f"lower_center must be 'mean' or 'zero', got {lower_center!r}")

    def rms(x: Tensor, c: Tensor) -> Tensor:
        return (((x - c).norm(dim=-1).square() * w).sum() / w.sum()).sqrt().clamp_min(1e-6)

    return EnergyStats(mu_up, mu_lo, rms(up, c_up), rms(lo, mu_lo), upper_center == "chunk_start")


def energy_pseudo_responsibility(actions: Tensor, valid: Tensor | None, stats: EnergyStats, alpha: float,
                                 upper: slice, lower: slice) -> Tensor:
    """Eq. 17: ``r~ = softmax(alpha * [e_lower, e_upper])`` -> ``[B, 2]`` (column 0: locomotion)."""
    e_lower = chunk_energy(actions[..., lower], valid, stats.mu_lower, stats.sigma_lower)
    up = actions[..., upper]
    center = up[:, :1] if stats.upper_from_chunk_start else stats.mu_upper
    e_upper = chunk_energy(up, valid, center, stats.sigma_upper)
    return torch.softmax(alpha * torch.stack([e_lower, e_upper], dim=-1), dim=-1)


def rise_objective(losses: Tensor, log_gate: Tensor, *, beta: float, warm: bool, pseudo: Tensor | None = None,
                   lambda_exp: float = 1.0, lambda_meta: float = 1.0, lambda_align: float = 1.0,
                   align_eps: float = 1e-4) -> tuple[Tensor, dict[str, Tensor]]:
    """Eq. 22 (``warm=False``) or Eq. 21 (``warm=True``, needs ``pseudo``).

    Args:
        losses: ``[B, M]`` per-expert losses (with gradient; Eq. 13).
        log_gate: ``[B, M]`` log of the meta-controller's gate (with gradient).
        beta: Eq. 14 temperature.
        pseudo: ``[B, M]`` energy pseudo-responsibility (no gradient), for the warm-up.

    Returns:
        ``(loss, parts)``; ``parts`` holds ``resp`` (Eq. 14, detached), ``exp``, ``meta``
        and, in the warm-up, ``align``.
    """
    resp = responsibilities(losses, beta)
    if not warm:
        l_exp, l_meta = expert_loss(resp, losses), meta_loss(resp, log_gate)
        return lambda_exp * l_exp + lambda_meta * l_meta, {"resp": resp, "exp": l_exp, "meta": l_meta}
    if pseudo is None:
        raise ValueError("rise_objective: the warm-up objective (Eq. 21) needs the pseudo-responsibility")
    pseudo = pseudo.detach()
    l_exp, l_meta = expert_loss(pseudo, losses), meta_loss(pseudo, log_gate)
    resp_grad = sparsemax_with_temperature(-losses, beta, dim=-1)  # Eq. 14 with gradient, for Eq. 20
    l_align = align_loss(pseudo, resp_grad, align_eps)
    loss = lambda_exp * l_exp + lambda_meta * l_meta + lambda_align * l_align
    return loss, {"resp": resp, "exp": l_exp, "meta": l_meta, "align": l_align}
