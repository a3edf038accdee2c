"""MIMO (paper: ``mimo_mobile-manipulation-cvae.md``): a CVAE with an ECM-Net encoder and an
MRF-Net decoder, registered as ``"mimo"``. Read top to bottom:

1. **CVAE encoder** (training only, §III-B.1-2, Alg. 1 line 3):
   :class:`~wamlab.models.mimo.ecm.ECMEncoder` maps the current state and the
   demonstrated chunk ``a_{t:t+K}`` to ``mu, log sigma^2`` of ``z`` (ECM-Net, linear in
   ``K``; or the ``softmax`` / ``fastformer`` / ``swiftformer`` variants), and
   ``z = mu + sigma * eps``.
2. **Tokens** (§III-B.3 "Visual Feature Extraction and Cross-Modal Fusion"): each camera
   through its own ResNet-style :class:`~wamlab.nn.vision.ConvEncoder` (independent
   weights, :func:`~wamlab.nn.vision.camera_encoders`), its grid flattened, projected to
   ``d`` and given fixed 2-D sin-cos positions + a camera embedding; the state split
   into joint / gripper / base parts ``X_q, X_g, X_b`` (``state_split``), each through its
   own Linear; ``X_z`` from ``z``. Concatenated: ``X_MRF = [X_1^vis..X_m^vis, X_q, X_g, X_b, X_z]``.
   With ``text_encoder`` set (a deviation, see :class:`MIMOConfig`), the instruction's
   sentence embedding through a Linear is one more token ``X_l``, placed before ``X_z``.
3. **MRF encoding** (§III-B.3 "Multi-Receptive Field Attention Encoding"):
   ``n_mrf_layers`` :class:`~wamlab.models.mimo.mrf.MRFBlock` over the 2-D token map
   (GRF: pooled global attention with ``round(alpha N_h)`` heads; LRF: ``k x k`` window
   attention with the rest) -> ``O_MRF``. ``decoder="act"`` (the "ECM-Net only" row)
   uses ACT's plain self-attention blocks over the same tokens instead.
4. **Action decoding** (§III-B.3 "Action Sequence Decoding"): a transformer decoder whose
   queries are *fixed* sin-cos positional embeddings (one per chunk step) cross-attending
   to ``O_MRF``, then an MLP to ``action_dim`` -> ``a_hat [B, K, A]``.
5. **Loss** (§III-B.1): ``L1`` over the unpadded chunk steps ``+ kl_weight * KL(q || N(0, I))``
   (ACT's weighting: 10); ``metrics`` = ``loss``, ``l1``, ``kl``.
6. **Inference** (Alg. 2): the encoder is removed, ``z = 0``, one deterministic forward
   pass per control step, and the overlapping chunks are averaged with ``w_i = exp(-m i)``
   (:class:`wamlab.policy.TemporalEnsembler`, on in both presets with ``m = 0.01``).

Deviations (CPU scale): wamlab's conv encoder stands in for ResNet18; dropout only on the
token embeddings entering each stack (as wamlab's ACT); see ``ecm.py`` / ``mrf.py`` for the
choices the paper leaves open.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.encoders.text import MINILM_DIM, get_text_encoder
from wamlab.models.common import (
    action_target,
    batch_size,
    current_frame,
    gaussian_kl,
    masked_regression_loss,
    task_list,
)
from wamlab.models.mimo.config import MIMOConfig
from wamlab.models.mimo.ecm import ECMEncoder
from wamlab.models.mimo.mrf import MRFBlock, TokenMap
from wamlab.nn.embed import sinusoidal_positions_1d, sinusoidal_positions_2d
from wamlab.nn.transformer import TransformerBlock
from wamlab.nn.vision import camera_encoders, grid_encoder
from wamlab.policy import Policy, register_policy

__all__ = ["MIMOConfig", "MIMOPolicy"]


@register_policy("mimo")
class MIMOPolicy(Policy):
    """MIMO CVAE (see the module docstring)."""

    config_class = MIMOConfig

    def __init__(self, config: MIMOConfig) -> None:
        super().__init__(config)
        c = config
        d = c.dim
        ratio = c.ffn_dim / d
        self.dropout = nn.Dropout(c.dropout)
        self.encoder = ECMEncoder(c.encoder, state_dim=c.state_dim, action_dim=c.action_dim, dim=d,
                                  latent_dim=c.latent_dim, n_layers=c.n_encoder_layers, n_heads=c.n_heads,
                                  ffn_ratio=ratio, max_len=c.chunk_size, kernel=c.conv_kernel)
        # tokens
        self.split = c.state_split or (c.state_dim,)
        self.state_proj = nn.ModuleList(nn.Linear(s, d) for s in self.split)
        self.latent_proj = nn.Linear(c.latent_dim, d)
        self.vision = camera_encoders(c.cameras, lambda: grid_encoder(c.vision_width, c.image_size),
                                      share=c.share_vision)
        grid, feat = 0, 0
        if c.cameras:
            first = self.vision[c.cameras[0]]
            grid, feat = first.grid_size, first.feature_dim
            self.image_proj = nn.ModuleDict({cam: nn.Linear(feat, d) for cam in c.cameras})
            self.register_buffer("image_pos", sinusoidal_positions_2d(grid, grid, d), persistent=False)
        self.grid = grid
        self._text = None  # frozen text encoder, built lazily (not part of the state dict)
        self.text_proj = nn.Linear(MINILM_DIM, d) if c.text_encoder is not None else None
        n_extra = len(self.split) + 1 + (self.text_proj is not None)
        # learned type embeddings: one per camera, one per state part, one for the
        # instruction (when there is one), one for z
        self.type_embed = nn.Parameter(torch.randn(len(c.cameras) + n_extra, d) * 0.02)
        n_vis = len(c.cameras) * grid * grid
        self.layout = TokenMap(n_vis, n_extra, width=grid if grid else n_extra, window=c.window,
                               grf_pool=c.grf_pool)
        if c.decoder == "mrf":
            self.mrf_blocks = nn.ModuleList(MRFBlock(d, c.n_heads, c.n_grf_heads, self.layout, ratio)
                                            for _ in range(c.n_mrf_layers))
        else:
            self.mrf_blocks = nn.ModuleList(TransformerBlock(d, c.n_heads, ratio) for _ in range(c.n_mrf_layers))
        self.memory_norm = nn.LayerNorm(d)
        self.register_buffer("queries", sinusoidal_positions_1d(c.chunk_size, d), persistent=False)
        self.dec_blocks = nn.ModuleList(TransformerBlock(d, c.n_heads, ratio, context_dim=d)
                                        for _ in range(c.n_decoder_layers))
        self.dec_norm = nn.LayerNorm(d)
        self.action_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, c.action_dim))

    def _state(self, obs: Mapping[str, Any]) -> Tensor:
        w = self.latent_proj.weight
        return current_frame(obs[keys.OBS_STATE], 1).to(device=w.device, dtype=w.dtype)

    def input_keys(self) -> list[str]:
        out = super().input_keys()
        return out + [keys.TASK] if self.text_proj is not None else out

    def _text_encoder(self):
        if self._text is None:
            self._text = get_text_encoder(self.config.text_encoder)
        return self._text

    # -- model
    def encode_latent(self, obs: Mapping[str, Any], actions: Tensor, is_pad: Tensor | None
                      ) -> tuple[Tensor, Tensor]:
        """``(mu, logvar)`` of ``q(z | s_t, a_{t:t+K})`` (ECM-Net), each ``[B, latent_dim]``."""
        return self.encoder(self._state(obs), actions, is_pad)

    def tokens(self, obs: Mapping[str, Any], z: Tensor) -> Tensor:
        """``X_MRF [B, N, d]``: camera grids, then ``X_q, X_g, X_b`` (the state parts), then
        ``X_l`` (the instruction, when conditioned on one), then ``X_z``."""
        c = self.config
        parts = []
        for i, cam in enumerate(c.cameras):
            img = current_frame(obs[keys.image_key(cam)], 3).to(self.device)
            fmap = self.vision[cam].feature_map(img)  # [B, C, g, g]
            tok = self.image_proj[cam](fmap.flatten(2).transpose(1, 2))
            parts.append(tok + self.image_pos.to(tok.dtype) + self.type_embed[i])
        state = self._state(obs)
        j = len(c.cameras)
        for s_i, (proj, chunk) in enumerate(zip(self.state_proj, state.split(list(self.split), dim=-1))):
            parts.append((proj(chunk) + self.type_embed[j + s_i]).unsqueeze(1))
        if self.text_proj is not None:
            emb = self._text_encoder().encode(task_list(obs[keys.TASK], state.shape[0]))
            emb = emb.to(device=state.device, dtype=state.dtype)
            parts.append((self.text_proj(emb) + self.type_embed[-2]).unsqueeze(1))
        parts.append((self.latent_proj(z.to(state.dtype)) + self.type_embed[-1]).unsqueeze(1))
        return torch.cat(parts, dim=1)

    def memory(self, obs: Mapping[str, Any], z: Tensor) -> Tensor:
        """``O_MRF [B, N, d]`` (the decoder's keys / values)."""
        x = self.dropout(self.tokens(obs, z))
        if self.config.decoder == "mrf":
            x = self.layout.to_map(x)
            for blk in self.mrf_blocks:
                x = blk(x)
            x = self.layout.from_map(x)
        else:
            for blk in self.mrf_blocks:
                x = blk(x)
        return self.memory_norm(x)

    def decode(self, obs: Mapping[str, Any], z: Tensor) -> Tensor:
        """The chunk ``[B, K, A]`` for observation ``obs`` and latent ``z [B, latent_dim]``."""
        memory = self.memory(obs, z)
        x = self.dropout(self.queries.to(memory.dtype).expand(z.shape[0], -1, -1))
        for blk in self.dec_blocks:
            x = blk(x, context=memory)
        return self.action_head(self.dec_norm(x))

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        c = self.config
        target, pad = action_target(batch, c, self.device, "mimo")
        mu, logvar = self.encode_latent(batch, target, pad)
        z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        kl = gaussian_kl(mu, logvar)
        pred = self.decode(batch, z)
        l1 = masked_regression_loss(pred, target, pad, "l1")
        loss = l1 + c.kl_weight * kl
        values = torch.stack([loss, l1, kl]).detach().tolist()
        return loss, dict(zip(("loss", "l1", "kl"), values))

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any]) -> Tensor:
        """Alg. 2 line 2: ``z = 0`` (the prior mean), no encoder, deterministic."""
        self.check_batch(obs, training=False)
        z = torch.zeros(batch_size(obs, self.config), self.config.latent_dim, device=self.device)
        return self.decode(obs, z)


