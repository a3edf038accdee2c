"""The GR00T-style observation tokenizer and DiT action head the flow policies share.

Used by the ``flow_dit`` baseline (GR00T N1.5), by RISE's shared backbone and its M
experts (RISE Eq. 8-9: M copies of :class:`FlowActionHead`), and by ACT's observation
tokens. Read top to bottom:

1. **Observation tokens** (:class:`ObservationTokenizer`): each camera's
   :class:`~wamlab.nn.vision.ConvEncoder` grid (``tokens()``) projected to the token width
   plus fixed 2-D sin-cos positions and a learned camera embedding; the state as one
   token; the instruction's token features from :func:`wamlab.encoders.text.get_text_encoder`
   (frozen, cached) through LayerNorm + Linear.
2. **DiT trunk** (:class:`FlowActionHead`): the noisy chunk ``x_tau [B, H, A]`` is
   embedded per step (+ learned positions); the sequence ``[prefix tokens, future tokens,
   action tokens]`` runs through ``n_layers`` :class:`~wamlab.nn.transformer.TransformerBlock`
   with adaLN-Zero driven by the flow time embedding; blocks built with a context
   cross-attend to the observation tokens (every block, or every other one as GR00T's
   ``interleave_self_attention``). A final adaLN-modulated LayerNorm + zero-initialised
   Linear reads the velocity ``u_hat = eps - x0`` (:mod:`wamlab.nn.flow`) off the action
   tokens.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.encoders.text import MINILM_DIM, get_text_encoder
from wamlab.models.common import current_frame, task_list
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.embed import AdaLNModulation, TimestepEmbedder, modulate, sinusoidal_positions_2d
from wamlab.nn.transformer import TransformerBlock
from wamlab.nn.vision import grid_encoder

__all__ = ["FlowActionHead", "ObservationTokenizer"]


# ----------------------------------------------------------------------------------
# observation tokens


class ObservationTokenizer(nn.Module):
    """Observation -> tokens ``[B, N, dim]`` and a key-padding mask ``[B, N]`` (or None).

    Token groups, each with a learned type embedding: ``"state"`` (one token from a
    Linear of ``observation.state``), ``"images"`` (per camera, the ConvEncoder grid
    ``grid x grid`` cells, row-major, + fixed 2-D sin-cos positions + a camera embedding)
    and ``"text"`` (the instruction's token features; padded tokens masked). The current
    (last) frame of a history is used.

    Args:
        dim: token width.
        cameras, state_dim: which inputs exist (``state_dim = 0``: no state token).
        image_size, vision_width, share_vision: the conv encoders.
        text_encoder: None or a :func:`~wamlab.encoders.text.get_text_encoder` kind;
            built lazily on first use (never part of the state dict).
    """

    def __init__(self, dim: int, *, cameras: Sequence[str], state_dim: int, image_size: int,
                 vision_width: int, share_vision: bool = False, text_encoder: str | None = None) -> None:
        super().__init__()
        self.dim, self.cameras, self.state_dim = dim, tuple(cameras), state_dim
        self.text_kind = text_encoder
        self.state_proj = nn.Linear(state_dim, dim) if state_dim > 0 else None
        if self.cameras:
            shared = grid_encoder(vision_width, image_size) if share_vision else None
            self.vision = nn.ModuleDict(
                {c: shared if shared is not None else grid_encoder(vision_width, image_size)
                 for c in self.cameras})
            first = self.vision[self.cameras[0]]
            proj = nn.Linear(first.feature_dim, dim) if share_vision else None
            self.image_proj = nn.ModuleDict(
                {c: proj if proj is not None else nn.Linear(first.feature_dim, dim) for c in self.cameras})
            self.grid = first.grid_size
            self.register_buffer("image_pos", sinusoidal_positions_2d(self.grid, self.grid, dim),
                                 persistent=False)
        else:
            self.vision, self.image_proj, self.grid = None, None, 0
        self.text_proj = (nn.Sequential(nn.LayerNorm(MINILM_DIM), nn.Linear(MINILM_DIM, dim))
                          if text_encoder is not None else None)
        self._text = None
        # learned type embeddings: state, text, then one per camera
        self.type_embed = nn.Parameter(torch.randn(2 + len(self.cameras), dim) * 0.02)

    @property
    def num_image_tokens(self) -> int:
        return len(self.cameras) * self.grid * self.grid

    def text_encoder(self):
        if self._text is None:
            self._text = get_text_encoder(self.text_kind)
        return self._text

    def input_keys(self) -> list[str]:
        out = [keys.OBS_STATE] if self.state_proj is not None else []
        out += [keys.image_key(c) for c in self.cameras]
        return out + ([keys.TASK] if self.text_proj is not None else [])

    def state_tokens(self, obs: Mapping[str, Any]) -> Tensor | None:
        """``[B, 1, dim]`` or None (no state)."""
        if self.state_proj is None:
            return None
        w = self.state_proj.weight
        state = current_frame(obs[keys.OBS_STATE], 1).to(device=w.device, dtype=w.dtype)
        if state.shape[-1] != self.state_dim:
            raise ValueError(f"{keys.OBS_STATE} has size {state.shape[-1]}, config.state_dim is {self.state_dim}")
        return (self.state_proj(state) + self.type_embed[0]).unsqueeze(1)

    def image_tokens(self, obs: Mapping[str, Any]) -> Tensor | None:
        """``[B, n_cameras * grid**2, dim]`` or None (no camera)."""
        if not self.cameras:
            return None
        out = []
        for i, cam in enumerate(self.cameras):
            img = current_frame(obs[keys.image_key(cam)], 3).to(self.image_pos.device)
            tok = self.image_proj[cam](self.vision[cam].tokens(img))
            out.append(tok + self.image_pos + self.type_embed[2 + i])
        return torch.cat(out, dim=1)

    def text_tokens(self, obs: Mapping[str, Any], batch: int) -> tuple[Tensor, Tensor] | None:
        """``([B, L, dim], valid [B, L])`` or None (no text encoder)."""
        if self.text_proj is None:
            return None
        feats, mask = self.text_encoder().encode_tokens(task_list(obs[keys.TASK], batch))
        w = self.text_proj[1].weight
        if feats.shape[0] != batch:
            raise ValueError(f"{keys.TASK} has {feats.shape[0]} instructions for a batch of {batch}")
        tok = self.text_proj(feats.to(device=w.device, dtype=w.dtype)) + self.type_embed[1]
        return tok, mask.to(w.device)

    def forward(self, obs: Mapping[str, Any], parts: Sequence[str] = ("state", "images", "text"),
                *, batch: int | None = None) -> tuple[Tensor, Tensor | None]:
        """Concatenate the requested groups (in ``parts`` order) -> ``(tokens, valid | None)``;
        the mask is None when every token is real. ``batch`` is B (needed only when text
        is the sole group and ``task`` is one string)."""
        chunks: list[tuple[Tensor, Tensor | None]] = []
        for part in parts:
            if part == "state":
                t = self.state_tokens(obs)
                if t is not None:
                    chunks.append((t, None))
            elif part == "images":
                t = self.image_tokens(obs)
                if t is not None:
                    chunks.append((t, None))
            elif part == "text":
                if self.text_proj is None:
                    continue
                if batch is None:
                    batch = chunks[0][0].shape[0] if chunks else len(task_list(obs[keys.TASK], 1))
                chunks.append(self.text_tokens(obs, batch))
            else:
                raise ValueError(f"unknown token group {part!r} (state, images, text)")
        if not chunks:
            raise ValueError("ObservationTokenizer: no token group produced tokens")
        tokens = torch.cat([t for t, _ in chunks], dim=1)
        if all(m is None for _, m in chunks):
            return tokens, None
        mask = torch.cat([m if m is not None else torch.ones(t.shape[:2], dtype=torch.bool, device=t.device)
                          for t, m in chunks], dim=1)
        return tokens, mask


# ----------------------------------------------------------------------------------
# the DiT trunk


class FlowActionHead(nn.Module):
    """DiT velocity network over a noisy action chunk (one "expert").

    ``forward(x [B, H, A], tau [B], *, context=None [B, M, context_dim], context_mask=None
    [B, M], prefix=None [B, P, dim], prefix_mask=None [B, P]) -> u_hat [B, H, A]``.

    * ``tau`` is wamlab's flow time (0 data, 1 noise), embedded by
      :class:`~wamlab.nn.embed.TimestepEmbedder` (scale 1000, like GR00T's 1000 buckets)
      and fed to every block's adaLN-Zero and to the final layer.
    * ``prefix`` tokens (e.g. the state token) precede ``n_future_tokens`` learned tokens
      and the action tokens in the self-attention sequence; masks are key padding
      (True = real token).
    * Built with ``context_dim``, blocks ``0, cross_every, 2 * cross_every, ...``
      cross-attend to ``context`` (required then); ``cross_every = 2`` is GR00T's
      interleaving.

    At initialisation every block is the identity (adaLN-Zero) and the output is zero.
    """

    def __init__(self, action_dim: int, horizon: int, dim: int, n_layers: int, n_heads: int,
                 ffn_ratio: float = 4.0, *, context_dim: int | None = None, cross_every: int = 1,
                 n_future_tokens: int = 0, qk_norm: bool = False) -> None:
        super().__init__()
        if cross_every < 1:
            raise ValueError(f"cross_every must be >= 1, got {cross_every}")
        self.action_dim, self.horizon, self.dim = action_dim, horizon, dim
        self.context_dim = context_dim
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.randn(horizon, dim) * 0.02)
        self.future_tokens = nn.Parameter(torch.randn(n_future_tokens, dim) * 0.02) if n_future_tokens else None
        self.time_embed = TimestepEmbedder(dim)
        self.blocks = nn.ModuleList(
            TransformerBlock(dim, n_heads, ffn_ratio, cond_dim=dim,
                             context_dim=context_dim if context_dim is not None and i % cross_every == 0 else None,
                             qk_norm=qk_norm)
            for i in range(n_layers))
        self.final_norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.final_mod = AdaLNModulation(dim, dim, 2)
        self.out = nn.Linear(dim, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor, tau: Tensor, *, context: Tensor | None = None,
                context_mask: Tensor | None = None, prefix: Tensor | None = None,
                prefix_mask: Tensor | None = None) -> Tensor:
        if x.ndim != 3 or tuple(x.shape[1:]) != (self.horizon, self.action_dim):
            raise ValueError(f"x must be [B, {self.horizon}, {self.action_dim}], got {tuple(x.shape)}")
        if self.context_dim is not None and context is None:
            raise ValueError("this FlowActionHead cross-attends: pass context")
        b = x.shape[0]
        cond = self.time_embed(tau.reshape(b).to(x.device))
        parts = [] if prefix is None else [prefix]
        if self.future_tokens is not None:
            parts.append(self.future_tokens.unsqueeze(0).expand(b, -1, -1))
        parts.append(self.action_in(x) + self.action_pos)
        seq = torch.cat(parts, dim=1)
        self_mask = None
        if prefix_mask is not None:
            rest = torch.ones(b, seq.shape[1] - prefix_mask.shape[1], dtype=torch.bool, device=seq.device)
            self_mask = key_padding_mask(torch.cat([prefix_mask.bool(), rest], dim=1))
        for blk in self.blocks:
            if blk.cross_attn is not None:
                seq = blk(seq, cond=cond, mask=self_mask, context=context, context_mask=context_mask)
            else:
                seq = blk(seq, cond=cond, mask=self_mask)
        h = seq[:, -self.horizon:]
        shift, scale = self.final_mod(cond)
        return self.out(modulate(self.final_norm(h), shift, scale))
