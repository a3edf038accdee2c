"""FLOMO: one transformer jointly denoises 3D scene-flow latents and actions (registered "flomo").

Paper: ../shared/papers/flomo_scene-flow-wam.md. Read top to bottom:

1. **Tokens** (§3.4, App. A.1). The sequence is ``[observation prefix | scene-flow tokens |
   future-video tokens | action tokens]`` (which of the middle groups exist is the
   variant, :data:`~wamlab.models.flomo.config.VARIANTS`):

   * *observation prefix*: the current view(s) encoded by the frozen reconstruction
     encoder (``z^o = E(o_0)``, the Wan VAE's stand-in), never noised;
   * *scene-flow tokens*: the RGB-rendered cumulative flow latents ``z^f`` (Eq. 3,
     :mod:`~wamlab.models.flomo.tokenize`), noisy; *video tokens*: the future RGB latents
     ``z^v = E(o_{1:T-1})``, noisy. All latent groups share one (1, p, p) patch
     projection in and one linear projection out ("reuse the backbone's own patchify and
     unpatchify"), plus fixed 2-D sin-cos positions, a learned frame embedding and a
     learned group embedding (camera / flow / video);
   * *action tokens*: each action ``a_i`` through a linear projection ``R^{d_a} -> R^d``
     plus a learned per-position embedding, read out by a linear projection back.

2. **Trunk**: ``n_layers`` :class:`~wamlab.nn.transformer.TransformerBlock` with
   bidirectional (full) self-attention over the whole sequence, cross-attention to the
   instruction's token features (frozen text encoder, the umT5 stand-in), adaLN-Zero
   driven by the embedding of the **single flow time shared by every modality** (§3.5).
   Human samples see only the first view (App. A.1): the other views' prefix tokens are
   masked out as keys.

3. **Objective** (§3.5, Eq. 4; wamlab's convention, :mod:`wamlab.nn.flow`: tau = 0 data):
   one ``tau ~ U[0, 1]`` per sample, ``x_tau = (1 - tau) x0 + tau eps`` and ``v = eps - x0``
   for every target ``x0 in {z^f, a, z^v}``;
   ``L = mean_b [lambda_f m^f_b |v^f - v^f_hat|^2 + lambda_a m^a_b |v^a - v^a_hat|^2 +
   lambda_v m^v_b |v^v - v^v_hat|^2]`` with per-sample masks ``m`` (``mask.flow``,
   ``mask.action``, ``mask.video``; human video has ``m^a = 0``) and the per-sample error
   a mean over that modality's elements (action steps past the episode end excluded).
   A masked modality contributes exactly zero loss and zero gradient (tested).

4. **Inverse-dynamics probe** (§4.4): with ``id_probe = "flow" | "video"`` the
   ground-truth future latents enter clean (no noise, no loss) and only actions are
   denoised: "predict future action chunks from ground-truth future signals".

5. **Inference** (§3.7, App. A.3): scene-flow (and video) and action tokens are drawn
   jointly from ``N(0, I)`` by ``num_inference_steps = 10`` Euler steps of one shared time
   on a grid shifted by ``shift = 5`` (:func:`wamlab.nn.flow.euler_sample_streams`, one
   stream per group; the paper integrates with UniPC),
   no classifier-free guidance; the observation prefix and text are encoded once per
   planning cycle, and all ``chunk_size = 16`` actions are executed before re-planning
   (``n_action_steps = 16``).

Deviations (scaled to the CPU): a ~1M-parameter trunk trained from scratch instead of
LoRA on a pretrained 5B video DiT; a per-frame conv autoencoder instead of the causal 3-D
Wan VAE (latent frames are kept at ``flow_frames`` offsets instead of a temporal stride
4); one adaLN time for all tokens, clean prefix included (Wan 2.2 TI2V gives the clean
first frame timestep 0 per token); Euler instead of UniPC.

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
FLOMO samples its joint action / scene-flow chunk from noise; the cpu preset integrates the action ODE from the prior's mean
(``noise_scale = 0``) at inference. FLOMO uses no state, so nothing is dropped. The
"paper" preset keeps the paper's sampler.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.encoders.registry import get_encoder
from wamlab.encoders.text import MINILM_DIM, get_text_encoder
from wamlab.models.common import current_frame, fill_padded_actions, task_list
from wamlab.models.flomo.config import (
    FUTURE_FLOW_LATENT,
    FUTURE_VIDEO_LATENT,
    MASK_FLOW,
    FlomoConfig,
    obs_latent_key,
)
from wamlab.models.flomo.tokenize import patchify, unpatchify
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.embed import AdaLNModulation, TimestepEmbedder, modulate, sinusoidal_positions_2d
from wamlab.nn.flow import FlowMatching, flow_loss
from wamlab.nn.transformer import TransformerBlock
from wamlab.policy import Policy, register_policy

__all__ = ["FUTURE_KEYS", "GROUPS", "FlomoDenoiser", "FlomoPolicy"]

GROUPS = ("image", "flow", "video", "action")
"""Token groups, in sequence order (the attention-share study's groups)."""

FUTURE_KEYS = {"flow": FUTURE_FLOW_LATENT, "video": FUTURE_VIDEO_LATENT}
_MASK_KEYS = {"flow": MASK_FLOW, "video": keys.MASK_VIDEO, "action": keys.MASK_ACTION}


class FlomoDenoiser(nn.Module):
    """The shared transformer (sections 1-2 of the module docstring).

    ``forward(obs [B, V, C, h, w], futures {name: [B, F, C, h, w]}, actions [B, H, A],
    tau [B], text=None (feats [B, L, D_text], valid [B, L]), prefix_valid=None [B, V])``
    returns ``{name: velocity [B, F, C, h, w]} | {"action": [B, H, A]}`` for the groups of
    ``config.targets`` and the action; groups in ``config.conditions`` enter clean.
    """

    def __init__(self, config: FlomoConfig, text_dim: int | None = None) -> None:
        super().__init__()
        c = self.config = config
        d = c.dim
        self.future_groups = tuple(g for g in ("flow", "video") if g in c.targets or g in c.conditions)
        self.use_prefix = c.id_probe is None or c.id_use_observation
        self.patch_in = nn.Linear(c.patch_dim, d)
        self.latent_out = nn.Linear(d, c.patch_dim)
        g = c.latent_size // c.patch
        self.register_buffer("spatial_pos", sinusoidal_positions_2d(g, g, d), persistent=False)
        self.frame_embed = nn.Parameter(torch.randn(len(c.flow_frames), d) * 0.02)
        self.camera_embed = nn.Parameter(torch.randn(len(c.cameras), d) * 0.02)
        self.group_embed = nn.ParameterDict({k: nn.Parameter(torch.randn(d) * 0.02) for k in self.future_groups})
        self.action_in = nn.Linear(c.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(c.chunk_size, d) * 0.02)
        self.action_out = nn.Linear(d, c.action_dim)
        self.time_embed = TimestepEmbedder(d)
        self.text_proj = (nn.Sequential(nn.LayerNorm(text_dim), nn.Linear(text_dim, d))
                          if text_dim is not None else None)
        self.blocks = nn.ModuleList(
            TransformerBlock(d, c.n_heads, c.ffn_ratio, cond_dim=d, context_dim=d if text_dim else None)
            for _ in range(c.n_layers))
        self.final_norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.final_mod = AdaLNModulation(d, d, 2)
        for lin in (self.latent_out, self.action_out):  # DiT: zero-initialised output layers
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    # -- layout
    def layout(self) -> list[tuple[str, int]]:
        """``[(group, n_tokens), ...]`` in sequence order (groups of :data:`GROUPS`)."""
        c = self.config
        out = [("image", len(c.cameras) * c.tokens_per_frame)] if self.use_prefix else []
        out += [(gname, len(c.flow_frames) * c.tokens_per_frame) for gname in self.future_groups]
        return out + [("action", c.chunk_size)]

    def token_groups(self) -> Tensor:
        """Group index (into :data:`GROUPS`) of every token, ``[N]``."""
        return torch.cat([torch.full((n,), GROUPS.index(gname), dtype=torch.long) for gname, n in self.layout()])

    def _latent_tokens(self, z: Tensor, frame_embed: Tensor) -> Tensor:
        # z [B, F, C, h, w] -> [B, F * tpf, d] with spatial + frame embeddings
        c = self.config
        tok = self.patch_in(patchify(z, c.patch))
        f = z.shape[1]
        pos = self.spatial_pos.repeat(f, 1) + frame_embed.repeat_interleave(c.tokens_per_frame, dim=0)
        return tok + pos

    def forward(self, obs: Tensor | None, futures: Mapping[str, Tensor], actions: Tensor, tau: Tensor,
                text: tuple[Tensor, Tensor] | None = None, prefix_valid: Tensor | None = None,
                ) -> dict[str, Tensor]:
        c = self.config
        b = actions.shape[0]
        parts, valid = [], []
        if self.use_prefix:
            if obs is None:
                raise ValueError("FlomoDenoiser: the observation prefix is missing")
            v = obs.shape[1]
            cams = self.camera_embed[:v].repeat_interleave(c.tokens_per_frame, dim=0)
            tok = self.patch_in(patchify(obs, c.patch)) + self.spatial_pos.repeat(v, 1) + cams
            parts.append(tok)
            pv = (prefix_valid if prefix_valid is not None
                  else torch.ones(b, v, dtype=torch.bool, device=tok.device))
            valid.append(pv.repeat_interleave(c.tokens_per_frame, dim=1))
        for gname in self.future_groups:
            z = futures[gname]
            parts.append(self._latent_tokens(z, self.frame_embed[: z.shape[1]]) + self.group_embed[gname])
            valid.append(torch.ones(b, parts[-1].shape[1], dtype=torch.bool, device=z.device))
        parts.append(self.action_in(actions) + self.action_pos)
        valid.append(torch.ones(b, c.chunk_size, dtype=torch.bool, device=actions.device))
        seq = torch.cat(parts, dim=1)
        allv = torch.cat(valid, dim=1)
        mask = None if bool(allv.all()) else key_padding_mask(allv)
        cond = self.time_embed(tau.reshape(b).to(seq.device))
        ctx = ctx_mask = None
        if self.text_proj is not None:
            if text is None:
                raise ValueError("FlomoDenoiser: this model cross-attends to text; pass text")
            feats, ctx_mask = text
            w = self.text_proj[1].weight
            ctx = self.text_proj(feats.to(device=w.device, dtype=w.dtype))
            ctx_mask = ctx_mask.to(w.device)
        for blk in self.blocks:
            if ctx is not None:
                seq = blk(seq, cond=cond, mask=mask, context=ctx, context_mask=ctx_mask)
            else:
                seq = blk(seq, cond=cond, mask=mask)
        shift, scale = self.final_mod(cond)
        h = modulate(self.final_norm(seq), shift, scale)
        out: dict[str, Tensor] = {}
        start = 0
        for gname, n in self.layout():
            if gname in c.targets:
                z = futures[gname]
                out[gname] = unpatchify(self.latent_out(h[:, start:start + n]), z.shape[1], c.latent_channels,
                                        c.latent_size, c.patch)
            start += n
        out["action"] = self.action_out(h[:, -c.chunk_size:])
        return out


@register_policy("flomo")
class FlomoPolicy(Policy):
    """FLOMO policy (see the module docstring); variants and the ID probe by config."""

    config_class = FlomoConfig

    @classmethod
    def prepare_data(cls, request: Any) -> Any:
        """``wamlab train``'s prepare hook (``wamlab.prepare``): a collected dataset -> this
        policy, its training and held-out data (:func:`wamlab.models.flomo.prepare.prepare_data`)."""
        # lazy: the data side (wamlab.data, pyarrow) is not needed to build the policy (`wamlab list policies`)
        from wamlab.models.flomo.prepare import prepare_data

        return prepare_data(request)

    def __init__(self, config: FlomoConfig) -> None:
        super().__init__(config)
        c = config
        self.net = FlomoDenoiser(c, MINILM_DIM if c.text_encoder is not None else None)
        self.flow = FlowMatching(schedule=c.time_schedule, num_steps=c.num_inference_steps, shift=c.shift,
                                 noise_scale=c.noise_scale)
        self._frozen: dict[str, nn.Module] = {}  # frozen encoder; a plain dict keeps it out of the state dict
        self._text = None

    # -- frozen encoders (lazy; not parameters of the policy)
    def set_encoder(self, encoder: nn.Module) -> None:
        """Use this frozen reconstruction encoder for observation images."""
        self._frozen["reconstruction"] = encoder

    def encoder(self) -> nn.Module:
        if "reconstruction" not in self._frozen:
            self._frozen["reconstruction"] = get_encoder("reconstruction", self.config.encoder_preset,
                                                         device=self.device, progress=False)
        return self._frozen["reconstruction"]

    def text_encoder(self):
        if self._text is None:
            self._text = get_text_encoder(self.config.text_encoder)
        return self._text

    # -- batch contract
    def frozen_encoders(self) -> tuple[tuple[str, str], ...]:
        return (("reconstruction", self.config.encoder_preset),)

    def input_keys(self) -> list[str]:
        out = [keys.image_key(cam) for cam in self.config.cameras] if self.net.use_prefix else []
        return out + ([keys.TASK] if self.config.text_encoder is not None else [])

    def target_keys(self) -> list[str]:
        return [keys.ACTION] + [FUTURE_KEYS[g] for g in (*self.config.targets, *self.config.conditions)]

    def check_batch(self, batch: Mapping[str, Any], *, training: bool = True) -> None:
        # observation latents may replace the raw images
        if not isinstance(batch, Mapping):
            raise TypeError(f"{self.name}: a batch must be a dict, got {type(batch).__name__}")
        needed = [k for k in self.input_keys()
                  if not (k.startswith(keys.OBS_IMAGES) and obs_latent_key(k.rsplit(".", 1)[1]) in batch)]
        needed += self.target_keys() if training else [FUTURE_KEYS[g] for g in self.config.conditions]
        for k in needed:
            if k not in batch:
                raise KeyError(f"{self.name}: batch has no key {k!r} (it has: {sorted(batch)})")

    # -- conditioning
    def observation_latents(self, batch: Mapping[str, Any]) -> Tensor | None:
        """``[B, V, C, h, w]``: precomputed ``observation.latent.<cam>`` or the frozen
        encoding of the current frame of ``observation.images.<cam>``."""
        if not self.net.use_prefix:
            return None
        dev = self.device
        out = []
        for cam in self.config.cameras:
            k = obs_latent_key(cam)
            if k in batch:
                z = batch[k].to(dev, torch.float32)
            else:
                img = current_frame(batch[keys.image_key(cam)], 3).to(dev)
                with torch.no_grad():
                    z = self.encoder().encode(img).float()
            out.append(z)
        return torch.stack(out, dim=1)

    def _text_tokens(self, batch: Mapping[str, Any], b: int) -> tuple[Tensor, Tensor] | None:
        if self.config.text_encoder is None:
            return None
        feats, mask = self.text_encoder().encode_tokens(task_list(batch[keys.TASK], b))
        return feats.to(self.device), mask.to(self.device)

    def _prefix_valid(self, batch: Mapping[str, Any], b: int) -> Tensor | None:
        if not self.config.human_single_view or len(self.config.cameras) < 2 or keys.EMBODIMENT not in batch:
            return None
        emb = batch[keys.EMBODIMENT]
        human = torch.tensor([e == "human" for e in ([emb] * b if isinstance(emb, str) else emb)],
                             device=self.device)
        valid = torch.ones(b, len(self.config.cameras), dtype=torch.bool, device=self.device)
        valid[:, 1:] = ~human[:, None]
        return valid

    def _encode(self, batch: Mapping[str, Any], b: int) -> dict[str, Any]:
        ctx: dict[str, Any] = {"obs": self.observation_latents(batch), "text": self._text_tokens(batch, b),
                               "prefix_valid": self._prefix_valid(batch, b)}
        ctx["conditions"] = {g: batch[FUTURE_KEYS[g]].to(self.device, torch.float32)
                             for g in self.config.conditions}
        return ctx

    def _mask(self, batch: Mapping[str, Any], name: str, b: int) -> Tensor:
        m = batch.get(_MASK_KEYS[name])
        if m is None:
            return torch.ones(b, device=self.device)
        return torch.as_tensor(m, device=self.device).reshape(b).float()

    # -- training
    def losses(self, batch: Mapping[str, Any], generator: torch.Generator | None = None
               ) -> tuple[Tensor, dict[str, Tensor], dict[str, Tensor]]:
        """``(loss, per-sample errors {name: [B]}, weights {name: [B]})`` of Eq. 4.

        ``generator`` fixes tau and eps (held-out evaluation); otherwise the global RNG.
        """
        c = self.config
        dev = self.device
        target = batch[keys.ACTION].to(dev, torch.float32)
        b = target.shape[0]
        if tuple(target.shape[1:]) != (c.chunk_size, c.action_dim):
            raise ValueError(f"flomo: {keys.ACTION} must be [B, {c.chunk_size}, {c.action_dim}], "
                             f"got {tuple(target.shape)}")
        pad = batch.get(keys.pad_key(keys.ACTION))
        pad = pad.to(dev, torch.bool) if pad is not None else None
        clean = {"action": fill_padded_actions(target, pad)}
        for g in c.targets:
            clean[g] = batch[FUTURE_KEYS[g]].to(dev, torch.float32)
        ctx = self._encode(batch, b)
        noisy, tau, _, u = self.flow.noisy_streams(clean, generator)  # one tau for every modality (§3.5)
        futures = {**ctx["conditions"], **{g: noisy[g] for g in c.targets}}
        pred = self.net(ctx["obs"], futures, noisy["action"], tau, ctx["text"], ctx["prefix_valid"])
        lam = {"flow": c.lambda_flow, "video": c.lambda_video, "action": c.lambda_action}
        errors, weights = {}, {}
        loss = target.new_zeros(())
        for name in clean:
            m = None if name != "action" or pad is None else ~pad
            errors[name] = flow_loss(pred[name], u[name], m, reduction="per_sample")
            weights[name] = lam[name] * self._mask(batch, name, b)
            # masked-out samples are multiplied by an exact 0: zero loss and zero gradient
            loss = loss + (weights[name] * errors[name]).sum() / b
        return loss, errors, weights

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        loss, errors, weights = self.losses(batch)
        vals = [loss.detach()]
        names = ["loss"]
        for name, e in errors.items():
            active = weights[name] > 0
            vals.append((e.detach() * active).sum() / active.sum().clamp_min(1))
            names.append(name)
        return loss, dict(zip(names, torch.stack(vals).tolist()))

    # -- inference
    @torch.no_grad()
    def sample(self, obs: Mapping[str, Any], *, noise: Mapping[str, Tensor] | None = None,
               generator: torch.Generator | None = None, callback=None) -> dict[str, Tensor]:
        """One planning cycle: jointly denoise the targets and the action chunk.

        ``noise``: the start of any of the streams (``"action"``, the targets); the others
        are drawn from the prior, action first. ``callback(step, tau, x, u_hat)`` sees the
        dicts of every step (:func:`wamlab.nn.flow.euler_sample_streams`).

        Returns ``{"action": [B, H, A], "flow"/"video": [B, F, C, h, w]}`` (targets only).
        """
        c = self.config
        key = keys.image_key(c.cameras[0])
        lat = obs_latent_key(c.cameras[0])
        if lat in obs:
            b = int(obs[lat].shape[0])
        elif key in obs:
            b = int(obs[key].shape[0])
        else:
            b = int(obs[FUTURE_KEYS[c.conditions[0]]].shape[0])
        dev = self.device
        ctx = self._encode(obs, b)
        shapes = {"action": (b, c.chunk_size, c.action_dim)}
        for g in c.targets:
            shapes[g] = (b, len(c.flow_frames), c.latent_channels, c.latent_size, c.latent_size)
        given = None if noise is None else {name: x.to(dev) for name, x in noise.items()}

        def velocity(state: dict[str, Tensor], tau: Tensor, step: int) -> dict[str, Tensor]:
            futures = {**ctx["conditions"], **{g: state[g] for g in c.targets}}
            return self.net(ctx["obs"], futures, state["action"], tau, ctx["text"], ctx["prefix_valid"])

        return self.flow.sample_streams(velocity, shapes, device=dev, generator=generator, noise=given,
                                        callback=callback)

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], *, noise: Mapping[str, Tensor] | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        self.check_batch(obs, training=False)
        return self.sample(obs, noise=noise, generator=generator)["action"]
