"""BC baseline: regress the action chunk from the current observation.

Read top to bottom:

1. **Inputs** (LeRobot keys, normalised outside the model): ``observation.state`` [B, S]
   and ``observation.images.<camera>`` [B, 3, H, W] for each configured camera (an extra
   time axis ``[B, T, ...]`` is allowed; the last, current, frame is used), and
   optionally the instruction ``task`` (list of B strings).
2. **Encoders**: a :class:`wamlab.nn.vision.ConvEncoder` per camera (or one shared) ->
   ``vision_out_dim`` each; a 2-layer state MLP -> ``state_hidden``; the instruction's
   sentence embedding (frozen, cached) through a linear layer -> ``state_hidden``.
3. **Trunk**: concatenation -> ``n_layers`` x (Linear, LayerNorm, GELU, Dropout) ->
   Linear to ``chunk_size * action_dim`` -> ``[B, H, A]``.
4. **Loss**: L1 or MSE against ``action`` over the positions where ``action_is_pad`` is
   False (mean over valid elements, :func:`~wamlab.models.common.masked_regression_loss`). ``metrics`` reports ``loss``, ``l1`` and ``mse``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.encoders.text import get_text_encoder
from wamlab.models.baselines.config import BCConfig
from wamlab.models.common import current_frame, masked_regression_loss, task_list
from wamlab.nn.vision import ConvEncoder, camera_encoders
from wamlab.policy import Policy, register_policy

__all__ = ["BCPolicy"]


def _mlp(in_dim: int, hidden: int, n_layers: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(n_layers):
        layers += [nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Dropout(dropout)]
        d = hidden
    return nn.Sequential(*layers)


@register_policy("bc")
class BCPolicy(Policy):
    """Action-chunk regression from state + per-camera conv features (+ instruction)."""

    config_class = BCConfig

    def __init__(self, config: BCConfig) -> None:
        super().__init__(config)
        c = config
        self.state_mlp = (
            nn.Sequential(nn.Linear(c.state_dim, c.state_hidden), nn.GELU(),
                          nn.Linear(c.state_hidden, c.state_hidden))
            if c.state_dim > 0 else None
        )

        def encoder() -> ConvEncoder:
            return ConvEncoder(3, c.vision_width, c.vision_out_dim, c.image_size,
                               pooling=c.pooling, num_keypoints=c.num_keypoints)

        self.vision = camera_encoders(c.cameras, encoder, share=c.share_vision)
        self._text = None  # frozen text encoder, built lazily (not part of the state dict)
        self.text_proj = None
        if c.text_encoder is not None:
            self.text_proj = nn.Linear(self._text_encoder().dim, c.state_hidden)
        in_dim = (c.state_hidden if self.state_mlp is not None else 0) + len(c.cameras) * c.vision_out_dim
        in_dim += c.state_hidden if self.text_proj is not None else 0
        self.trunk = _mlp(in_dim, c.hidden_dim, c.n_layers, c.dropout)
        self.head = nn.Linear(c.hidden_dim if c.n_layers > 0 else in_dim, c.chunk_size * c.action_dim)

    def _text_encoder(self):
        if self._text is None:
            self._text = get_text_encoder(self.config.text_encoder)
        return self._text

    def input_keys(self) -> list[str]:
        out = super().input_keys()
        return out + [keys.TASK] if self.config.text_encoder is not None else out

    # -- model
    def _features(self, obs: Mapping[str, Any]) -> Tensor:
        feats = []
        device = self.device
        if self.state_mlp is not None:
            state = current_frame(obs[keys.OBS_STATE], 1).to(device=device, dtype=torch.float32)
            if state.shape[-1] != self.config.state_dim:
                raise ValueError(
                    f"bc: {keys.OBS_STATE} has size {state.shape[-1]}, config.state_dim is {self.config.state_dim}"
                )
            feats.append(self.state_mlp(state))
        for cam, enc in self.vision.items():
            feats.append(enc(current_frame(obs[keys.image_key(cam)], 3).to(device)))
        if self.text_proj is not None:
            task = obs[keys.TASK]
            batch = feats[0].shape[0] if feats else 1
            emb = self._text_encoder().encode(task_list(task, batch)).to(device)
            feats.append(self.text_proj(emb))
        return torch.cat(feats, dim=-1)

    def _chunk(self, obs: Mapping[str, Any]) -> Tensor:
        h = self.head(self.trunk(self._features(obs)))
        return h.view(h.shape[0], self.config.chunk_size, self.config.action_dim)

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        pred = self._chunk(batch)
        target = batch[keys.ACTION].to(pred.device, torch.float32)
        if tuple(target.shape[1:]) != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(
                f"bc: {keys.ACTION} must be [B, {self.config.chunk_size}, {self.config.action_dim}], "
                f"got {tuple(target.shape)}"
            )
        pad = batch.get(keys.pad_key(keys.ACTION))
        pad = pad.to(pred.device) if pad is not None else None
        l1 = masked_regression_loss(pred.float(), target, pad, "l1")
        mse = masked_regression_loss(pred.float(), target, pad, "mse")
        loss = l1 if self.config.loss == "l1" else mse
        values = torch.stack([loss, l1, mse]).detach().tolist()  # one host sync
        return loss, dict(zip(("loss", "l1", "mse"), values))

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any]) -> Tensor:
        self.check_batch(obs, training=False)
        return self._chunk(obs)
