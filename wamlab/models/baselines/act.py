"""ACT baseline (Zhao et al. 2023, "Action Chunking with Transformers"), registered as ``"act"``.

MIMO's strongest baseline (Table I) and the CVAE that MIMO itself builds on. Read top
to bottom:

1. **CVAE encoder** (training only): the sequence ``[CLS, state, a_1, ..., a_H]`` (each
   projected to ``dim``, + fixed 1-D sin-cos positions) through
   ``n_vae_encoder_layers`` self-attention blocks; padded chunk steps are masked out of
   the attention (key padding), so they never influence ``z``. The CLS output gives
   ``mu`` and ``log sigma^2`` of the style variable ``z`` (``latent_dim``), and
   ``z = mu + sigma * eps`` (reparameterisation).
2. **Observation tokens** (:class:`~wamlab.models.dit.ObservationTokenizer`):
   the state token and each camera's ConvEncoder grid (``tokens()``) with fixed 2-D
   sin-cos positions, as ACT's ResNet features + DETR sine positions.
3. **Transformer encoder**: ``[z token, state token, image tokens]`` (the z and state
   tokens carry learned embeddings) through ``n_encoder_layers`` self-attention blocks.
   With ``text_encoder`` set (a deviation, see :class:`ACTConfig`), the instruction's
   token features follow the image tokens; padded text tokens are masked out of the
   encoder's self-attention and of the decoder's cross-attention.
4. **Transformer decoder**: ``H`` fixed learned positional queries (DETR's
   ``query_embed``) through ``n_decoder_layers`` blocks of self-attention +
   cross-attention to the encoder output + FFN, then LayerNorm and a Linear to
   ``action_dim`` -> the chunk ``[B, H, A]``.
5. **Loss**: ``L1`` over unpadded steps + ``kl_weight * KL(q(z | s, a) || N(0, I))``
   (KL summed over latent dims, averaged over the batch, as ACT); ``metrics`` reports
   ``loss``, ``l1`` and ``kl``.
6. **Inference**: no encoder, ``z = 0`` (the prior mean), a deterministic forward
   pass. Temporal ensembling is the :class:`~wamlab.policy.Policy` base's, switched on
   by ``temporal_ensemble_m`` (both presets: ``m = 0.01``, one chunk per step).

Differences from the reference code: pre-norm blocks (ACT/DETR are post-norm), positions
added once at the input (DETR re-adds them in every layer), dropout only on the token
embeddings entering each stack (``dropout``), a conv encoder instead of ResNet18, and
the CVAE head initialised small so that ``q(z)`` starts at the prior (KL ~ 0 at init).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.models.baselines.config import ACTConfig
from wamlab.models.common import (
    action_target,
    batch_size,
    current_frame,
    gaussian_kl,
    masked_regression_loss,
)
from wamlab.models.dit import ObservationTokenizer
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.embed import sinusoidal_positions_1d
from wamlab.nn.transformer import TransformerBlock
from wamlab.policy import Policy, register_policy

__all__ = ["ACTPolicy"]


def _blocks(n: int, dim: int, heads: int, ffn_ratio: float, context: bool = False) -> nn.ModuleList:
    return nn.ModuleList(TransformerBlock(dim, heads, ffn_ratio, context_dim=dim if context else None)
                         for _ in range(n))


@register_policy("act")
class ACTPolicy(Policy):
    """CVAE action-chunk transformer (see the module docstring)."""

    config_class = ACTConfig

    def __init__(self, config: ACTConfig) -> None:
        super().__init__(config)
        c = config
        ratio = c.ffn_dim / c.dim
        self.dropout = nn.Dropout(c.dropout)
        # CVAE encoder q(z | state, actions)
        if c.use_vae:
            self.vae_cls = nn.Parameter(torch.randn(c.dim) * 0.02)
            self.vae_state = nn.Linear(c.state_dim, c.dim) if c.state_dim > 0 else None
            self.vae_action = nn.Linear(c.action_dim, c.dim)
            n_vae = 1 + (c.state_dim > 0) + c.chunk_size
            self.register_buffer("vae_pos", sinusoidal_positions_1d(n_vae, c.dim), persistent=False)
            self.vae_blocks = _blocks(c.n_vae_encoder_layers, c.dim, c.n_heads, ratio)
            self.vae_norm = nn.LayerNorm(c.dim)
            self.vae_head = nn.Linear(c.dim, 2 * c.latent_dim)
            nn.init.normal_(self.vae_head.weight, std=1e-3)  # q(z) starts at the prior
            nn.init.zeros_(self.vae_head.bias)
        # decoder p(a | obs, z)
        self.tokenizer = ObservationTokenizer(c.dim, cameras=c.cameras, state_dim=c.state_dim,
                                              image_size=c.image_size, vision_width=c.vision_width,
                                              share_vision=c.share_vision, text_encoder=c.text_encoder)
        self.latent_proj = nn.Linear(c.latent_dim, c.dim)
        self.latent_embed = nn.Parameter(torch.randn(c.dim) * 0.02)
        self.enc_blocks = _blocks(c.n_encoder_layers, c.dim, c.n_heads, ratio)
        self.enc_norm = nn.LayerNorm(c.dim)
        self.queries = nn.Parameter(torch.randn(c.chunk_size, c.dim) * 0.02)
        self.dec_blocks = _blocks(c.n_decoder_layers, c.dim, c.n_heads, ratio, context=True)
        self.dec_norm = nn.LayerNorm(c.dim)
        self.action_head = nn.Linear(c.dim, c.action_dim)

    def input_keys(self) -> list[str]:
        out = super().input_keys()
        return out + [keys.TASK] if self.config.text_encoder is not None else out

    # -- model
    def encode_latent(self, batch: Mapping[str, Any], actions: Tensor, is_pad: Tensor | None
                      ) -> tuple[Tensor, Tensor]:
        """``(mu, logvar)`` of ``q(z | state, actions)``, each ``[B, latent_dim]``."""
        b = actions.shape[0]
        parts = [self.vae_cls.expand(b, 1, -1)]
        if self.vae_state is not None:
            w = self.vae_state.weight
            state = current_frame(batch[keys.OBS_STATE], 1).to(device=w.device, dtype=w.dtype)
            parts.append(self.vae_state(state).unsqueeze(1))
        parts.append(self.vae_action(actions))
        x = self.dropout(torch.cat(parts, dim=1) + self.vae_pos)
        mask = None
        if is_pad is not None and bool(is_pad.any()):
            head = torch.ones(b, x.shape[1] - actions.shape[1], dtype=torch.bool, device=x.device)
            mask = key_padding_mask(torch.cat([head, ~is_pad], dim=1))
        for blk in self.vae_blocks:
            x = blk(x, mask=mask)
        mu, logvar = self.vae_head(self.vae_norm(x[:, 0])).float().chunk(2, dim=-1)
        return mu, logvar  # float32 even under autocast: the KL of a near-prior q is tiny

    def decode(self, obs: Mapping[str, Any], z: Tensor) -> Tensor:
        """The action chunk ``[B, H, A]`` for observation ``obs`` and style ``z [B, latent_dim]``."""
        tokens, valid = self.tokenizer(obs, parts=("state", "images", "text"), batch=z.shape[0])
        z_tok = (self.latent_proj(z) + self.latent_embed).unsqueeze(1)
        memory = self.dropout(torch.cat([z_tok, tokens], dim=1))
        if valid is not None:  # the z token is always real
            valid = torch.cat([valid.new_ones(valid.shape[0], 1), valid], dim=1)
        mask = None if valid is None else key_padding_mask(valid)
        for blk in self.enc_blocks:
            memory = blk(memory, mask=mask)
        memory = self.enc_norm(memory)
        x = self.dropout(self.queries.expand(z.shape[0], -1, -1))
        for blk in self.dec_blocks:
            x = blk(x, context=memory, context_mask=valid)
        return self.action_head(self.dec_norm(x))

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        c = self.config
        target, pad = action_target(batch, c, self.device, "act")
        if c.use_vae:
            mu, logvar = self.encode_latent(batch, target, pad)
            z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
            kl = gaussian_kl(mu, logvar)
        else:
            z = target.new_zeros(target.shape[0], c.latent_dim)
            kl = target.new_zeros(())
        pred = self.decode(batch, z)
        l1 = masked_regression_loss(pred, target, pad, "l1")
        loss = l1 + c.kl_weight * kl
        values = torch.stack([loss, l1, kl]).detach().tolist()  # one host sync
        return loss, dict(zip(("loss", "l1", "kl"), values))

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any]) -> Tensor:
        """Deterministic: ``z = 0`` (the prior mean), no CVAE encoder."""
        self.check_batch(obs, training=False)
        z = torch.zeros(batch_size(obs, self.config), self.config.latent_dim, device=self.device)
        return self.decode(obs, z)
