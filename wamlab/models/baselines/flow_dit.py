"""Single-expert flow-matching DiT action head (GR00T N1.5 style), registered as ``"flow_dit"``.

This is the "GR00T" baseline of RISE (Sec. V-D, "a single-expert VLA baseline") and of
Being-M0.7 (GR00T-N1.6), and the trunk RISE's multi-expert head instantiates M times.
Read top to bottom:

1. **Observation tokens** (:class:`ObservationTokenizer`, shared with ACT): each camera's
   :class:`~wamlab.nn.vision.ConvEncoder` grid (``tokens()``) projected to the token width
   plus fixed 2-D sin-cos positions and a learned camera embedding; the state as one
   token; the instruction's token features from :func:`wamlab.encoders.text.get_text_encoder`
   (frozen, cached) through LayerNorm + Linear. Optional self-attention layers over
   these tokens play GR00T's ``vl_self_attention``.
2. **DiT trunk** (:class:`FlowActionHead`, the reusable part): the noisy chunk
   ``x_tau [B, H, A]`` is embedded per step (+ learned positions); the sequence
   ``[prefix tokens, future tokens, action tokens]`` runs through ``n_layers``
   :class:`~wamlab.nn.transformer.TransformerBlock` with adaLN-Zero driven by the flow
   time embedding; blocks built with a context cross-attend to the observation tokens
   (every block, or every other one as GR00T's ``interleave_self_attention``). A final
   adaLN-modulated LayerNorm + zero-initialised Linear reads the velocity off the action
   tokens.
3. **Conditioning**: ``"cross"`` (default, GR00T): the state token is the sequence
   prefix, image and text tokens are cross-attention context. ``"prefix"``: every
   observation token is prepended to the sequence and there is no cross-attention.
4. **Flow matching** (:mod:`wamlab.nn.flow`, the one convention: tau = 0 data, 1 noise):
   training draws ``tau`` from Beta(1.5, 1) mapped as in pi0 / GR00T (``s = 0.999``,
   emphasising the noisy end), ``x_tau = (1 - tau) a + tau eps``, and regresses
   ``u = eps - a`` with :func:`~wamlab.nn.flow.flow_loss` over the unpadded chunk steps.
   Padded steps of the target are first replaced by the last valid action
   (:func:`fill_padded_actions`), so the values past an episode's end never reach the
   loss, not even through the network input. GR00T / RISE write the opposite time
   convention (``tau' = 1`` data); wamlab's ``tau = 1 - tau'`` is the same path.
5. **Inference**: :func:`~wamlab.nn.flow.euler_sample` from ``N(0, I)`` at tau = 1 to 0
   with ``num_inference_steps`` (K = 4 as GR00T / RISE Eq. 12) uniform Euler steps; the
   observation is encoded once per chunk.

Extending (RISE): build one :class:`ObservationTokenizer` and M :class:`FlowActionHead`;
:meth:`FlowDiTPolicy.encode_observation` returns the keyword arguments every head takes,
so a mixture is ``sum_i g_i * head_i(x, tau, **ctx)``.

Shared helpers used by the other baselines (ACT, Diffusion Policy) also live here:
:func:`obs_history`, :func:`fill_padded_actions`, :func:`action_target`.

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
GR00T puts the state token in the DiT sequence and samples from noise; the cpu preset drops the state for half of the training samples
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
from wamlab.encoders.text import MINILM_DIM
from wamlab.models.baselines.config import FlowDiTConfig
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.embed import AdaLNModulation, TimestepEmbedder, modulate, sinusoidal_positions_2d
from wamlab.nn.flow import FlowMatching, flow_loss
from wamlab.nn.transformer import TransformerBlock
from wamlab.nn.vision import grid_encoder
from wamlab.policy import Policy, PolicyConfig, register_policy

__all__ = [
    "FlowActionHead",
    "FlowDiTPolicy",
    "ObservationTokenizer",
    "action_target",
    "batch_size",
    "fill_padded_actions",
    "obs_history",
]


# ----------------------------------------------------------------------------------
# helpers shared by the baselines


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


def _tasks(task: Any, batch: int) -> list[str]:
    return [task] * batch if isinstance(task, str) else list(task)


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
            from wamlab.encoders.text import get_text_encoder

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
        state = obs_history(obs[keys.OBS_STATE], 1, 1)[:, -1].to(device=w.device, dtype=w.dtype)
        if state.shape[-1] != self.state_dim:
            raise ValueError(f"{keys.OBS_STATE} has size {state.shape[-1]}, config.state_dim is {self.state_dim}")
        return (self.state_proj(state) + self.type_embed[0]).unsqueeze(1)

    def image_tokens(self, obs: Mapping[str, Any]) -> Tensor | None:
        """``[B, n_cameras * grid**2, dim]`` or None (no camera)."""
        if not self.cameras:
            return None
        out = []
        for i, cam in enumerate(self.cameras):
            img = obs_history(obs[keys.image_key(cam)], 3, 1)[:, -1].to(self.image_pos.device)
            tok = self.image_proj[cam](self.vision[cam].tokens(img))
            out.append(tok + self.image_pos + self.type_embed[2 + i])
        return torch.cat(out, dim=1)

    def text_tokens(self, obs: Mapping[str, Any], batch: int) -> tuple[Tensor, Tensor] | None:
        """``([B, L, dim], valid [B, L])`` or None (no text encoder)."""
        if self.text_proj is None:
            return None
        feats, mask = self.text_encoder().encode_tokens(_tasks(obs[keys.TASK], batch))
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
                    batch = chunks[0][0].shape[0] if chunks else len(_tasks(obs[keys.TASK], 1))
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


def batch_size(obs: Mapping[str, Any], config: PolicyConfig) -> int:
    """B of an observation: from ``observation.state``, else the first camera's images
    (every config has one of them)."""
    key = keys.OBS_STATE if config.state_dim > 0 else keys.image_key(config.cameras[0])
    return int(obs[key].shape[0])


# ----------------------------------------------------------------------------------
# the reusable DiT trunk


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
        target, pad = action_target(batch, self.config, self._device(), self.name)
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
        return self.flow.sample(lambda x, t: self.velocity(x, t, cond), shape, device=self._device(),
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
    def _device(self) -> torch.device:
        return self.head.out.weight.device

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
            state = obs_history(obs[keys.OBS_STATE], 1, 1)[:, -1].to(device=w.device, dtype=w.dtype)
            if state.shape[-1] != c.state_dim:
                raise ValueError(f"flow_dit: {keys.OBS_STATE} has size {state.shape[-1]}, "
                                 f"config.state_dim is {c.state_dim}")
            out["prefix"] = self.state_proj(state).unsqueeze(1)
        return out

    def velocity(self, x: Tensor, tau: Tensor, ctx: Mapping[str, Tensor | None]) -> Tensor:
        """``u_hat = eps - x0`` estimated at ``(x_tau, tau)`` given the encoded observation."""
        return self.head(x, tau, **ctx)
