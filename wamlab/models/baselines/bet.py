"""Behavior Transformer (Shafiullah et al. 2022), registered as ``"bet"``.

MIMO's Table I baseline "BeT": continuous actions are split into a discrete *bin* (one
of ``k`` k-means centres) plus a continuous *offset*, so one network can put mass on
several modes. Read top to bottom:

1. **Bins, fitted before training** (:meth:`BeTPolicy.prepare`): :func:`fit_bins` runs
   deterministic k-means++ + Lloyd (float64 torch, seeded) on every training action
   (one ``action_dim`` vector per frame) and stores the centres in the buffer
   ``bin_centers`` (saved with the checkpoint). :func:`wamlab.train.train` has no fit
   hook, so call ``policy.prepare(dataset, normalizer=normalizer)`` yourself before
   ``train(policy, dataset, ..., normalizer=normalizer)``: ``train()`` normalises every
   batch before the forward, so the bins must be fitted in the same normalised space
   (pass the same normalizer, or already-normalised actions). ``forward`` and
   ``predict_action_chunk`` raise until the bins are fitted.
2. **Frame tokens**: for each of the last ``window`` observation frames (fewer if the
   batch has fewer), ``observation.state`` and one spatial-softmax
   :class:`~wamlab.nn.vision.ConvEncoder` vector per camera, concatenated, projected to
   ``dim``, plus a learned position (aligned so the current frame always has the last one).
3. **Causal transformer** (minGPT-style): ``n_layers`` pre-norm
   :class:`~wamlab.nn.transformer.TransformerBlock` with a causal mask; the output at the
   current frame predicts, for each of the ``H = chunk_size`` chunk steps, ``k`` bin
   logits and ``k`` offsets ``[k, A]``.
4. **Loss**: each target action's bin is its nearest centre; focal loss
   (``focal_gamma``; 0 = cross-entropy) on the bin logits plus ``offset_loss_scale`` x
   the MSE between the *true* bin's predicted offset and the residual
   ``a - centre[bin]``, both over the unpadded chunk steps. ``metrics``: ``loss``,
   ``bin`` (focal), ``offset`` (MSE), ``bin_acc`` (argmax accuracy).
5. **Sampling**: a bin from ``softmax(logits / temperature)`` (``temperature = 0``:
   argmax), then ``action = centre[bin] + offset[bin]``.

Differences from the reference: the original supervises every position of the window
with its own action; wamlab's windows carry actions only from the current frame on, so
the loss is on the current position's chunk (chunk 1 in the "paper" preset = BeT's one
action per step). BeT's image encoder was a frozen pretrained ResNet18 ("not jointly
optimized", MIMO Sec. IV-C); wamlab trains its conv encoder jointly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.models.baselines.config import BeTConfig
from wamlab.models.common import action_target, masked_regression_loss, obs_history
from wamlab.nn.transformer import TransformerBlock
from wamlab.nn.vision import ConvEncoder, camera_encoders
from wamlab.policy import Policy, register_policy

__all__ = ["BeTPolicy", "assign_bins", "decode_actions", "encode_actions", "fit_bins", "focal_loss"]

_CHUNK_ELEMS = 1 << 21  # elements of one [rows, k, A] difference block in the distance loop


# ----------------------------------------------------------------------------------
# k-means action bins


def _nearest(x: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
    """Index of the nearest centre and the squared distance to it, for rows of ``x [N, A]``.

    Exact elementwise differences (no matmul expansion), in blocks of rows; ties go to
    the lowest centre index.
    """
    n, k = x.shape[0], centers.shape[0]
    rows = max(1, _CHUNK_ELEMS // max(1, k * x.shape[1]))
    idx = torch.empty(n, dtype=torch.long, device=x.device)
    d2 = torch.empty(n, dtype=x.dtype, device=x.device)
    for s in range(0, n, rows):
        d = (x[s:s + rows, None, :] - centers[None]).square().sum(-1)  # [rows, k]
        d2[s:s + rows], idx[s:s + rows] = d.min(dim=1)
    return idx, d2


def fit_bins(actions: Tensor | np.ndarray, k: int, seed: int = 0, iters: int = 50,
             tol: float = 1e-10) -> Tensor:
    """k-means action bins: ``actions [..., A]`` -> centres ``[k, A]`` (float32).

    Deterministic for a given ``seed``: k-means++ seeding (first centre uniform, each
    next one drawn with probability proportional to the squared distance to the chosen
    ones) from a seeded ``torch.Generator``, then Lloyd iterations in float64 until no
    centre moves more than ``tol`` or ``iters`` is reached. A cluster that empties is
    re-seeded with the point farthest from its centre. With fewer distinct points than
    ``k`` some centres coincide.
    """
    x = torch.as_tensor(np.asarray(actions) if not isinstance(actions, Tensor) else actions)
    if x.ndim < 1:
        raise ValueError(f"fit_bins: actions must be [..., A], got shape {tuple(x.shape)}")
    x = x.detach().reshape(-1, x.shape[-1]).to("cpu", torch.float64)
    n = x.shape[0]
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"fit_bins: k must be an int >= 1, got {k!r}")
    if n < k:
        raise ValueError(f"fit_bins: {n} actions are fewer than k={k} bins")
    if not torch.isfinite(x).all():
        raise ValueError("fit_bins: actions contain NaN or inf")
    g = torch.Generator().manual_seed(int(seed))
    centers = torch.empty(k, x.shape[1], dtype=torch.float64)
    centers[0] = x[int(torch.randint(n, (1,), generator=g))]
    d2 = (x - centers[0]).square().sum(-1)
    for j in range(1, k):
        total = float(d2.sum())
        i = (int(torch.multinomial(d2 / total, 1, generator=g)) if total > 0
             else int(torch.randint(n, (1,), generator=g)))
        centers[j] = x[i]
        d2 = torch.minimum(d2, (x - centers[j]).square().sum(-1))
    for _ in range(iters):
        labels, d2 = _nearest(x, centers)
        counts = torch.bincount(labels, minlength=k)
        sums = torch.zeros_like(centers).index_add_(0, labels, x)
        new = sums / counts.clamp_min(1).unsqueeze(1).to(x.dtype)
        for j in torch.nonzero(counts == 0).flatten().tolist():
            far = int(torch.argmax(d2))
            new[j] = x[far]
            d2[far] = 0.0
        moved = float((new - centers).abs().max())
        centers = new
        if moved <= tol:
            break
    return centers.float()


def assign_bins(actions: Tensor, centers: Tensor) -> Tensor:
    """Nearest-centre index of every action: ``[..., A] -> [...]`` (long)."""
    flat = actions.reshape(-1, actions.shape[-1])
    idx, _ = _nearest(flat, centers.to(flat.dtype))
    return idx.view(actions.shape[:-1])


def encode_actions(actions: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
    """``(bin [...], offset [..., A])`` with ``offset = action - centers[bin]`` (the residual)."""
    idx = assign_bins(actions, centers)
    return idx, actions - centers.to(actions.dtype)[idx]


def decode_actions(bins: Tensor, offsets: Tensor, centers: Tensor) -> Tensor:
    """``centers[bin] + offset``: the inverse of :func:`encode_actions`."""
    return centers.to(offsets.dtype)[bins] + offsets


def focal_loss(logits: Tensor, target: Tensor, gamma: float, valid: Tensor | None = None) -> Tensor:
    """Mean focal loss ``-(1 - p_t)^gamma log p_t`` (Lin et al. 2017; ``gamma = 0`` is CE).

    ``logits [..., k]``, ``target [...]`` (long), ``valid [...]`` bool (None = all); 0
    when nothing is valid.
    """
    logp = torch.log_softmax(logits.float(), dim=-1).gather(-1, target.unsqueeze(-1)).squeeze(-1)
    loss = -((1.0 - logp.exp()).clamp_min(0.0).pow(gamma)) * logp if gamma > 0 else -logp
    if valid is None:
        return loss.mean()
    w = valid.to(loss.dtype)
    return (loss * w).sum() / w.sum().clamp_min(1.0)


# ----------------------------------------------------------------------------------
# the policy


@register_policy("bet")
class BeTPolicy(Policy):
    """k-means bins + offsets from a causal transformer over the observation window."""

    config_class = BeTConfig

    def __init__(self, config: BeTConfig) -> None:
        super().__init__(config)
        c = config

        def encoder() -> ConvEncoder:
            return ConvEncoder(3, c.vision_width, c.vision_out_dim, c.image_size,
                               pooling="spatial_softmax", num_keypoints=c.num_keypoints)

        self.vision = camera_encoders(c.cameras, encoder, share=c.share_vision)
        self.obs_proj = nn.Linear(c.state_dim + len(c.cameras) * c.vision_out_dim, c.dim)
        self.pos = nn.Parameter(torch.randn(c.window, c.dim) * 0.02)
        self.dropout = nn.Dropout(c.dropout)
        self.blocks = nn.ModuleList(TransformerBlock(c.dim, c.n_heads, c.ffn_ratio) for _ in range(c.n_layers))
        self.norm = nn.LayerNorm(c.dim)
        h, k, a = c.chunk_size, c.n_bins, c.action_dim
        self.bin_head = nn.Linear(c.dim, h * k)
        self.offset_head = nn.Linear(c.dim, h * k * a)
        self.register_buffer("bin_centers", torch.zeros(k, a))
        self.register_buffer("bins_fitted", torch.zeros((), dtype=torch.bool))

    def observation_history(self) -> tuple[int, int]:
        """``(window, 1)``: the last ``window`` control steps, consecutive (BeT's context)."""
        return self.config.window, 1

    # -- bins
    def prepare(self, data: Any, *, normalizer: Any = None, is_pad: Tensor | None = None,
                max_frames: int | None = None) -> Tensor:
        """Fit the k-means bins on the training actions; returns the centres ``[k, A]``.

        Args:
            data: actions (tensor / array ``[..., A]``), a
                :class:`~wamlab.data.reader.WamDataset` or
                :class:`~wamlab.data.windows.WindowDataset` (every frame's action of its
                episodes, read without decoding images), or any map-style dataset of
                dicts with ``action`` (and ``action_is_pad``), iterated.
            normalizer: the normalizer that :func:`wamlab.train.train` will apply
                (its ``normalize({"action": ...})``), so bins live in the model's space.
            is_pad: padding mask ``[...]`` for tensor input (True = ignore).
            max_frames: iterate at most this many samples of a generic dataset.
        """
        actions = self._collect_actions(data, is_pad, max_frames)
        if normalizer is not None:
            norm = getattr(normalizer, "normalize", normalizer)
            actions = norm({keys.ACTION: actions})[keys.ACTION]
        if actions.shape[-1] != self.config.action_dim:
            raise ValueError(f"bet.prepare: actions have size {actions.shape[-1]}, "
                             f"config.action_dim is {self.config.action_dim}")
        c = self.config
        centers = fit_bins(actions, c.n_bins, seed=c.kmeans_seed, iters=c.kmeans_iters)
        self.bin_centers.copy_(centers.to(self.bin_centers.device))
        self.bins_fitted.fill_(True)
        return centers

    def _collect_actions(self, data: Any, is_pad: Tensor | None, max_frames: int | None) -> Tensor:
        if isinstance(data, Tensor | np.ndarray):
            x = torch.as_tensor(data).float()
            x = x.reshape(-1, x.shape[-1])
            if is_pad is not None:
                x = x[~torch.as_tensor(is_pad).bool().reshape(-1)]
            return x
        base, episodes, key = data, None, keys.ACTION
        if hasattr(data, "dataset") and hasattr(data, "episodes") and hasattr(data.dataset, "episode"):
            base, episodes = data.dataset, [int(e) for e in data.episodes]  # a WindowDataset
            key = getattr(data, "action_key", None) or keys.ACTION
        if hasattr(base, "episode") and hasattr(base, "num_episodes"):
            eps = episodes if episodes is not None else range(base.num_episodes)
            parts = [np.asarray(base.episode(e, keys=[key])[key], dtype=np.float32) for e in eps]
            if not parts:
                raise ValueError("bet.prepare: the dataset has no episodes")
            return torch.from_numpy(np.concatenate(parts, axis=0))
        rows = []
        n = len(data) if max_frames is None else min(len(data), max_frames)
        for i in range(n):
            item = data[i]
            a = torch.as_tensor(item[keys.ACTION]).float()
            a = a.reshape(-1, a.shape[-1])
            pad = item.get(keys.pad_key(keys.ACTION))
            if pad is not None:
                a = a[~torch.as_tensor(pad).bool().reshape(-1)]
            rows.append(a)
        if not rows:
            raise ValueError("bet.prepare: the dataset is empty")
        return torch.cat(rows)

    def _check_fitted(self) -> None:
        if not bool(self.bins_fitted):
            raise RuntimeError("bet: the k-means action bins are not fitted; call "
                               "policy.prepare(dataset, normalizer=...) before training "
                               "(wamlab.train.train has no fit hook)")

    # -- model
    def _head(self, obs: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
        """``(logits [B, H, k], offsets [B, H, k, A])`` for the current frame."""
        c, device = self.config, self.device
        feats = []
        if c.state_dim > 0:
            state = obs_history(obs[keys.OBS_STATE], 1, c.window, pad=False).to(device, torch.float32)
            if state.shape[-1] != c.state_dim:
                raise ValueError(f"bet: {keys.OBS_STATE} has size {state.shape[-1]}, config.state_dim is {c.state_dim}")
            feats.append(state)
        for cam, enc in self.vision.items():
            img = obs_history(obs[keys.image_key(cam)], 3, c.window, pad=False).to(device)
            feats.append(enc(img.flatten(0, 1)).view(img.shape[0], img.shape[1], -1))
        t = min(f.shape[1] for f in feats)
        x = torch.cat([f[:, f.shape[1] - t:] for f in feats], dim=-1)
        x = self.dropout(self.obs_proj(x) + self.pos[c.window - t:])
        causal = torch.ones(t, t, dtype=torch.bool, device=device).tril()
        for blk in self.blocks:
            x = blk(x, mask=causal)
        h = self.norm(x[:, -1])
        b = h.shape[0]
        logits = self.bin_head(h).view(b, c.chunk_size, c.n_bins)
        offsets = self.offset_head(h).view(b, c.chunk_size, c.n_bins, c.action_dim)
        return logits, offsets

    def decode(self, logits: Tensor, offsets: Tensor, temperature: float | None = None,
               generator: torch.Generator | None = None) -> Tensor:
        """Sample a bin per chunk step and return ``centre[bin] + offset[bin]`` ``[B, H, A]``."""
        temp = self.config.temperature if temperature is None else temperature
        if temp <= 0:
            bins = logits.argmax(-1)
        else:
            probs = torch.softmax(logits.float() / temp, dim=-1)
            bins = torch.multinomial(probs.flatten(0, 1), 1, generator=generator).view(logits.shape[:-1])
        chosen = offsets.gather(2, bins[..., None, None].expand(-1, -1, 1, offsets.shape[-1])).squeeze(2)
        return decode_actions(bins, chosen, self.bin_centers)

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        self._check_fitted()
        c = self.config
        target, pad = action_target(batch, c, self.device, "bet")
        logits, offsets = self._head(batch)
        bins, residual = encode_actions(target, self.bin_centers)
        valid = None if pad is None else ~pad
        bin_loss = focal_loss(logits, bins, c.focal_gamma, valid)
        chosen = offsets.gather(2, bins[..., None, None].expand(-1, -1, 1, c.action_dim)).squeeze(2)
        offset_loss = masked_regression_loss(chosen, residual, pad, "mse")
        loss = bin_loss + c.offset_loss_scale * offset_loss
        hit = (logits.argmax(-1) == bins).float()
        acc = hit.mean() if valid is None else (hit * valid).sum() / valid.sum().clamp_min(1)
        values = torch.stack([loss, bin_loss, offset_loss, acc]).detach().tolist()
        return loss, dict(zip(("loss", "bin", "offset", "bin_acc"), values))

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], *, temperature: float | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        """Sampled chunk ``[B, H, A]`` (``temperature`` defaults to the config's)."""
        self.check_batch(obs, training=False)
        self._check_fitted()
        logits, offsets = self._head(obs)
        return self.decode(logits, offsets, temperature, generator)
