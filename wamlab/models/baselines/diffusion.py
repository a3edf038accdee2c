"""Diffusion Policy (Chi et al. 2023) trained by flow matching, registered as ``"diffusion"``.

MIMO's "DP" baseline (Table I). The network is Diffusion Policy's CNN variant; only the
generative objective changes: DDPM noise prediction becomes wamlab's flow matching
(:mod:`wamlab.nn.flow`), with the same conditioning. Read top to bottom:

1. **Observation features** (Chi's "obs as global cond"): for each of the last
   ``n_obs_steps`` frames, ``observation.state`` and per camera a
   :class:`~wamlab.nn.vision.ConvEncoder` with spatial-softmax keypoints (Chi: GroupNorm
   ResNet18 + spatial softmax) -> ``vision_out_dim``; everything is concatenated into one
   vector ``g [B, n_obs_steps * (S + n_cameras * vision_out_dim)]``. A history shorter
   than ``n_obs_steps`` is padded by repeating its first frame.
2. **Denoiser**: :class:`ConditionalUnet1D`, a 1-D temporal conv U-Net over the action
   chunk ``[B, A, H]`` (time as the conv axis). Every residual block is FiLM-conditioned
   on ``[flow-time embedding, g]``: a Mish + Linear maps it to a per-channel scale and
   bias (``film_scale``; bias only otherwise) applied after the block's first conv.
   Levels follow ``down_dims`` with stride-2 down- and transposed-conv up-sampling and
   skip connections, laid out as Chi's ``ConditionalUnet1D``.
3. **Flow matching instead of DDPM**: ``tau ~ U[0, 1)`` (``time_schedule``; DDPM also
   draws its step uniformly), ``x_tau = (1 - tau) a + tau eps``, the U-Net predicts the
   velocity ``u = eps - a`` (tau = 0 data, 1 noise; the sin-cos embedding takes
   ``1000 * tau`` like DDPM's step index), loss
   :func:`~wamlab.nn.flow.flow_loss` over the unpadded steps (padded targets are first
   filled with the last valid action, :func:`~wamlab.models.baselines.flow_dit.fill_padded_actions`).
   ``metrics``: ``loss`` and ``flow``.
4. **Inference**: :func:`~wamlab.nn.flow.euler_sample` with ``num_inference_steps``
   Euler steps from ``N(0, I)`` (DDPM: 100 denoising steps).

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
Diffusion Policy conditions on the state and samples from noise; the cpu preset drops the state for half of the training samples
(``state_dropout``) and integrates the action ODE from the prior's mean (``noise_scale
= 0``) at inference, since a small head fed the state copies it and ignores its camera.
The "paper" preset keeps the paper's inputs and sampler.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.models.baselines.config import DiffusionConfig
from wamlab.models.baselines.flow_dit import FlowChunkPolicy
from wamlab.models.common import obs_history
from wamlab.nn.embed import TimestepEmbedder
from wamlab.nn.flow import FlowMatching
from wamlab.nn.vision import ConvEncoder, camera_encoders
from wamlab.policy import register_policy

__all__ = ["ConditionalUnet1D", "DiffusionPolicy", "FiLMResidualBlock"]


class _ConvGNMish(nn.Sequential):
    """Conv1d (same length) -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_ch), nn.Mish())


class FiLMResidualBlock(nn.Module):
    """Two conv blocks with FiLM after the first: ``x [B, C_in, T], cond [B, D] -> [B, C_out, T]``.

    ``h = conv1(x); h = scale(cond) * h + bias(cond)`` (or ``h + bias``), ``h = conv2(h)``,
    plus a 1x1 conv residual when the channel counts differ.
    """

    def __init__(self, in_ch: int, out_ch: int, cond_dim: int, kernel_size: int, n_groups: int,
                 film_scale: bool = True) -> None:
        super().__init__()
        self.out_ch, self.film_scale = out_ch, film_scale
        self.conv1 = _ConvGNMish(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = _ConvGNMish(out_ch, out_ch, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, out_ch * (2 if film_scale else 1)))
        self.residual = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.conv1(x)
        film = self.film(cond).unsqueeze(-1)  # [B, C or 2C, 1]
        if self.film_scale:
            scale, bias = film.chunk(2, dim=1)
            h = scale * h + bias
        else:
            h = h + film
        return self.conv2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s FiLM-conditioned 1-D temporal U-Net, as a velocity network.

    ``forward(x [B, H, A], tau [B], global_cond [B, C]) -> [B, H, A]``; ``H`` must be
    divisible by ``2 ** (len(down_dims) - 1)``.

    Layout (as the reference ``ConditionalUnet1D``): level ``i`` has two residual blocks
    to ``down_dims[i]`` channels, keeps a skip, then halves the length (not after the
    last level); two middle blocks; going up, each level concatenates the skip of the
    same length, runs two blocks down to the previous level's channels and doubles the
    length; a final conv block and a 1x1 conv back to ``A`` channels. (As in the
    reference, the skip of the finest level is not used.)
    """

    def __init__(self, action_dim: int, cond_dim: int, down_dims: Sequence[int], kernel_size: int = 5,
                 n_groups: int = 8, time_embed_dim: int = 128, film_scale: bool = True) -> None:
        super().__init__()
        dims = [action_dim, *down_dims]
        self.factor = 2 ** (len(down_dims) - 1)
        self.time_embed = TimestepEmbedder(time_embed_dim, freq_dim=time_embed_dim)
        c = time_embed_dim + cond_dim

        def block(i: int, o: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(i, o, c, kernel_size, n_groups, film_scale)

        n = len(down_dims)
        self.down = nn.ModuleList()
        for i in range(n):
            self.down.append(nn.ModuleList([
                block(dims[i], dims[i + 1]), block(dims[i + 1], dims[i + 1]),
                nn.Conv1d(dims[i + 1], dims[i + 1], 3, stride=2, padding=1) if i < n - 1 else nn.Identity()]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for i in reversed(range(1, n)):  # levels n-1 .. 1: in dims[i+1] (+ skip), out dims[i]
            self.up.append(nn.ModuleList([
                block(2 * dims[i + 1], dims[i]), block(dims[i], dims[i]),
                nn.ConvTranspose1d(dims[i], dims[i], 4, stride=2, padding=1)]))
        self.final = nn.Sequential(_ConvGNMish(dims[1], dims[1], kernel_size, n_groups),
                                   nn.Conv1d(dims[1], action_dim, 1))

    def forward(self, x: Tensor, tau: Tensor, global_cond: Tensor) -> Tensor:
        if x.shape[1] % self.factor:
            raise ValueError(f"chunk length {x.shape[1]} must be divisible by {self.factor}")
        cond = torch.cat([self.time_embed(tau.reshape(x.shape[0])), global_cond], dim=-1)
        h = x.transpose(1, 2)  # [B, A, H]
        skips = []
        for b1, b2, down in self.down:
            h = b2(b1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for blk in self.mid:
            h = blk(h, cond)
        for b1, b2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(b2(b1(h, cond), cond))
        return self.final(h).transpose(1, 2)


@register_policy("diffusion")
class DiffusionPolicy(FlowChunkPolicy):
    """Diffusion-Policy U-Net over the action chunk, trained and sampled by flow matching."""

    config_class = DiffusionConfig

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__(config)
        c = config

        def encoder() -> ConvEncoder:
            return ConvEncoder(3, c.vision_width, c.vision_out_dim, c.image_size,
                               pooling="spatial_softmax", num_keypoints=c.num_keypoints)

        self.vision = camera_encoders(c.cameras, encoder, share=c.share_vision)
        self.obs_dim = c.state_dim + len(c.cameras) * c.vision_out_dim
        self.unet = ConditionalUnet1D(c.action_dim, c.n_obs_steps * self.obs_dim, c.down_dims,
                                      c.kernel_size, c.n_groups, c.time_embed_dim, c.film_scale)
        self.flow = FlowMatching(schedule=c.time_schedule, num_steps=c.num_inference_steps, shift=c.shift,
                                 noise_scale=c.noise_scale)

    def observation_history(self) -> tuple[int, int]:
        """``(n_obs_steps, 1)``: the last ``n_obs_steps`` control steps, consecutive (``T_o``)."""
        return self.config.n_obs_steps, 1

    def encode_observation(self, obs: Mapping[str, Any]) -> Tensor:
        """The global condition ``[B, n_obs_steps * obs_dim]`` (frames oldest first)."""
        c, device = self.config, self.device
        n = c.n_obs_steps
        feats = []
        if c.state_dim > 0:
            state = obs_history(obs[keys.OBS_STATE], 1, n).to(device=device, dtype=torch.float32)
            if state.shape[-1] != c.state_dim:
                raise ValueError(f"diffusion: {keys.OBS_STATE} has size {state.shape[-1]}, "
                                 f"config.state_dim is {c.state_dim}")
            feats.append(state)
        for cam, enc in self.vision.items():
            img = obs_history(obs[keys.image_key(cam)], 3, n).to(device)  # [B, n, 3, H, W]
            b = img.shape[0]
            feats.append(enc(img.flatten(0, 1)).view(b, n, -1))
        return torch.cat(feats, dim=-1).flatten(1)

    def velocity(self, x: Tensor, tau: Tensor, cond: Tensor) -> Tensor:
        """``u_hat = eps - x0`` at ``(x_tau, tau)`` given the global condition."""
        return self.unet(x, tau, cond)

