"""Single-expert flow-matching DiT action head (GR00T N1.5 style), registered as ``"flow_dit"``.

This is the "GR00T" baseline of RISE (Sec. V-D, "a single-expert VLA baseline") and of
Being-M0.7 (GR00T-N1.6), and the trunk RISE's multi-expert head instantiates M times.
Read top to bottom:

1. **Observation tokens** (:class:`~wamlab.models.dit.ObservationTokenizer`, shared with
   ACT and RISE): per camera the ConvEncoder grid with 2-D sin-cos positions, the state
   token, the instruction's token features. Optional self-attention layers over these
   tokens play GR00T's ``vl_self_attention``.
2. **DiT trunk** (:class:`~wamlab.models.dit.FlowActionHead`, the part RISE's experts
   reuse): adaLN-Zero blocks over ``[prefix, future tokens, noisy action tokens]``,
   cross-attending to the observation context, reading the velocity off the action tokens.
3. **Conditioning**: ``"cross"`` (default, GR00T): the state token is the sequence
   prefix, image and text tokens are cross-attention context. ``"prefix"``: every
   observation token is prepended to the sequence and there is no cross-attention.
4. **Flow matching** (:mod:`wamlab.nn.flow`, the one convention: tau = 0 data, 1 noise):
   training draws ``tau`` from Beta(1.5, 1) mapped as in pi0 / GR00T (``s = 0.999``,
   emphasising the noisy end), ``x_tau = (1 - tau) a + tau eps``, and regresses
   ``u = eps - a`` with :func:`~wamlab.nn.flow.flow_loss` over the unpadded chunk steps.
   Padded steps of the target are first replaced by the last valid action
   (:func:`~wamlab.models.common.fill_padded_actions`), so the values past an episode's end never reach the
   loss, not even through the network input. GR00T / RISE write the opposite time
   convention (``tau' = 1`` data); wamlab's ``tau = 1 - tau'`` is the same path.
5. **Inference**: :func:`~wamlab.nn.flow.euler_sample` from ``N(0, I)`` at tau = 1 to 0
   with ``num_inference_steps`` (K = 4 as GR00T / RISE Eq. 12) uniform Euler steps; the
   observation is encoded once per chunk.

Extending (RISE): build one ``ObservationTokenizer`` and M ``FlowActionHead``;
:meth:`FlowDiTPolicy.encode_observation` returns the keyword arguments every head takes,
so a mixture is ``sum_i g_i * head_i(x, tau, **ctx)``. :class:`FlowChunkPolicy` holds the
objective and sampler the flow baselines share (this one and Diffusion Policy).

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
GR00T puts the state token in the DiT sequence and samples from noise; the cpu preset drops the state for half of the training samples
(``state_dropout``) and integrates the action ODE from the prior's mean (``noise_scale
= 0``) at inference, since a small head fed the state copies it and ignores its camera.
The "paper" preset keeps the paper's inputs and sampler.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.models.baselines.config import FlowDiTConfig
from wamlab.models.common import action_target, batch_size, current_frame, fill_padded_actions
from wamlab.models.dit import FlowActionHead, ObservationTokenizer
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.flow import FlowMatching, flow_loss
from wamlab.nn.transformer import TransformerBlock
from wamlab.policy import Policy, register_policy

__all__ = ["FlowChunkPolicy", "FlowDiTPolicy"]


# ----------------------------------------------------------------------------------
# the policy


class FlowChunkPolicy(Policy):
    """The flow-matching action-chunk objective and sampler shared by the flow baselines.

    Subclasses define ``encode_observation(obs)`` (any conditioning object) and
    ``velocity(x_tau, tau, cond)``, and carry ``self.flow`` (a
    :class:`wamlab.nn.flow.FlowMatching`). Training: masked velocity loss on the chunk,
    padded actions forward-filled before noising. Inference: Euler from noise at tau = 1.
    """

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        target, pad = action_target(batch, self.config, self.device, self.name)
        cond = self.encode_observation(batch)
        x_tau, tau, _, u = self.flow.noisy(fill_padded_actions(target, pad))
        loss = flow_loss(self.velocity(x_tau, tau, cond), u, None if pad is None else ~pad)
        value = float(loss.detach())
        return loss, {"loss": value, "flow": value}

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], *, noise: Tensor | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        """Euler-integrate the flow from ``noise`` (default ``N(0, I)``) at tau = 1 to tau = 0."""
        self.check_batch(obs, training=False)
        cond = self.encode_observation(obs)
        shape = (batch_size(obs, self.config), self.config.chunk_size, self.config.action_dim)
        return self.flow.sample(lambda x, t: self.velocity(x, t, cond), shape, device=self.device,
                                dtype=torch.float32, generator=generator, noise=noise)


@register_policy("flow_dit")
class FlowDiTPolicy(FlowChunkPolicy):
    """GR00T-style flow-matching DiT action head over conv image tokens (+ text)."""

    config_class = FlowDiTConfig

    def __init__(self, config: FlowDiTConfig) -> None:
        super().__init__(config)
        c = config
        cross = c.conditioning == "cross"
        ctx_dim = (c.context_dim or c.dim) if cross else c.dim
        has_context = cross and (bool(c.cameras) or c.text_encoder is not None)
        # "cross" with neither camera nor text: the state token is the only input
        self.tokenizer = ObservationTokenizer(
            ctx_dim, cameras=c.cameras, state_dim=c.state_dim if not cross else 0,
            image_size=c.image_size, vision_width=c.vision_width, share_vision=c.share_vision,
            text_encoder=c.text_encoder) if has_context or not cross else None
        # GR00T puts the state token in the DiT sequence, outside the backbone context
        self.state_proj = nn.Linear(c.state_dim, c.dim) if cross and c.state_dim > 0 else None
        self.context_blocks = nn.ModuleList(
            TransformerBlock(ctx_dim, c.n_heads, c.ffn_ratio, qk_norm=c.qk_norm)
            for _ in range(c.n_context_layers if has_context or not cross else 0))
        self.context_norm = nn.LayerNorm(ctx_dim) if len(self.context_blocks) else None
        self.head = FlowActionHead(
            c.action_dim, c.chunk_size, c.dim, c.n_layers, c.n_heads, c.ffn_ratio,
            context_dim=ctx_dim if has_context else None, cross_every=2 if c.interleave else 1,
            n_future_tokens=c.n_future_tokens, qk_norm=c.qk_norm)
        self.flow = FlowMatching(schedule=c.time_schedule, alpha=c.time_alpha, beta=c.time_beta,
                                 s=c.time_s, num_steps=c.num_inference_steps, shift=c.shift,
                                 noise_scale=c.noise_scale)

    def input_keys(self) -> list[str]:
        out = super().input_keys()
        return out + [keys.TASK] if self.config.text_encoder is not None else out

    # -- model
    def encode_observation(self, obs: Mapping[str, Any]) -> dict[str, Tensor | None]:
        """Keyword arguments of :meth:`FlowActionHead.forward` (context / prefix and masks)."""
        c = self.config
        if c.conditioning == "prefix":
            tokens, mask = self.tokenizer(obs, batch=batch_size(obs, c))
            for blk in self.context_blocks:
                tokens = blk(tokens, mask=None if mask is None else key_padding_mask(mask))
            if self.context_norm is not None:
                tokens = self.context_norm(tokens)
            return {"prefix": tokens, "prefix_mask": mask}
        out: dict[str, Tensor | None] = {}
        if self.head.context_dim is not None:
            tokens, mask = self.tokenizer(obs, parts=("images", "text"), batch=batch_size(obs, c))
            for blk in self.context_blocks:
                tokens = blk(tokens, mask=None if mask is None else key_padding_mask(mask))
            if self.context_norm is not None:
                tokens = self.context_norm(tokens)
            out["context"], out["context_mask"] = tokens, mask
        if self.state_proj is not None:
            w = self.state_proj.weight
            state = current_frame(obs[keys.OBS_STATE], 1).to(device=w.device, dtype=w.dtype)
            if state.shape[-1] != c.state_dim:
                raise ValueError(f"flow_dit: {keys.OBS_STATE} has size {state.shape[-1]}, "
                                 f"config.state_dim is {c.state_dim}")
            out["prefix"] = self.state_proj(state).unsqueeze(1)
        return out

    def velocity(self, x: Tensor, tau: Tensor, ctx: Mapping[str, Tensor | None]) -> Tensor:
        """``u_hat = eps - x0`` estimated at ``(x_tau, tau)`` given the encoded observation."""
        return self.head(x, tau, **ctx)
