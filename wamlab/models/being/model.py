"""Being-M0.7: a latent world-action model (MoT video-motion prior + action expert).

Read top to bottom; each part cites the paper (../shared/papers/being-m0.7_latent-wam-humanoid.md).

1. **Factorisation** (§3.1, Eq. 1): ``P(Z_Q, M_Q, a_q | Z_C, M_C, I, O_q) ~=
   P(a_q | Z_Q, M_Q, O_q, I) P(Z_Q, M_Q | Z_C, M_C, I)``: a prior world-action model
   (:class:`PriorWAM`) and a future-conditioned action expert (:class:`ActionExpert`).
2. **Inputs** (§3.2, §3.3 "Multimodal Input Embedding"): visual latents ``z_t`` of the
   frozen semantic encoder (``wamlab.encoders``; DINO in the paper; at cpu scale it is
   weak, see its docstring, and used anyway), ``P`` tokens per frame, and the 22-D
   unified head-root motion ``m_t`` (``wamlab.sim.motion``). Separate learned input
   projections per modality, sinusoidal temporal positions of the aligned frame index,
   learned modality-type embeddings (and a learned per-slot embedding of a frame's visual
   tokens). Both are standardised inside the model with stored stats (buffers) because
   they are window-level quantities the dataset does not hold; the geometry losses need
   the physical motion back.
3. **Video-motion MoT** (§3.3): ``wamlab.nn.mot.MoTBlock`` (modality-specific norms,
   QKV / output projections and FFNs, one shared attention, per-modality cross-attention
   to the instruction features, per-modality adaLN by the sinusoidal flow-time
   embedding). FFN ratios 6 (video) and 2 (motion), Table 2.
4. **Chunk attention mask** (§3.3): context tokens attend within the history only; noisy
   future tokens attend to all history and to each other
   (``wamlab.nn.attention.chunk_mask_from_flags``), AND-ed per sample with the validity
   of each key (a missing modality or a padded frame is never attended).
5. **Heads** (§3.3): per-modality adaLN + zero-initialised linear outputs give velocity
   fields in the latent and the motion space.
6. **Mixed-modality objective** (§3.4): flow matching with tau ~ U(0, 1) (wamlab's
   convention: tau = 0 data, ``x_tau = (1 - tau) x0 + tau eps``, ``u = eps - x0``) on the
   future tokens only, ``L_V`` and ``L_M`` masked by the sample's available modalities,
   ``L_geom = lambda_traj L_traj + lambda_lv L_local-vel`` (App. A.3) on the clean-motion
   estimate ``m_hat_0 = m_tau - tau u_M`` (``wamlab.sim.motion.traj_loss`` /
   ``local_vel_loss``), whenever motion is available. Pretraining objective:
   ``E_VM[L_V + L_M + L_geom] + E_V[L_V] + E_M[L_M + L_geom]``.
7. **Action expert** (§3.3, App. A.4): its layer ``j`` lets the action tokens attend to
   ``[H_{l_j}(tau), A^j, O_q]``: the prior's hidden video-motion sequence *before* the
   connected prior layer ``l_j`` (one-based, spread uniformly over the depth), its own
   action tokens, and the robot-observation tokens (current egocentric latent from the
   same frozen encoder, proprioception, normalised execution progress, and the motion
   feedback token of §3.4). Information flows one way: nothing of the expert enters the
   prior. The prior's states enter through per-layer key/value projections, which is
   what the runtime caches (App. A.5 "policy-side key-value caches").
8. **Post-training** (§3.4): ``L_V + L_M + lambda_a L_A`` (+ ``L_geom`` if
   ``geom_in_posttrain``) with one tau per sample shared by prior and expert (the expert
   reads ``H(tau)`` of the prior's pass at that tau); ``freeze_prior`` detaches it.
9. **Inference** (§3.4, App. A.5): :meth:`BeingPolicy.prior_rollout` runs N = 10 Euler
   steps of the prior (the latent and motion streams of
   :meth:`~wamlab.nn.flow.FlowMatching.sample_streams`, one time) and keeps, per step n, the
   expert-side K/V of the connected layers (``H_n``) and the step's clean-motion estimate
   (the plan); :meth:`BeingPolicy.expert_rollout` integrates the action chunk over the same
   N times, using ``H_n`` at step n. Refresh
   and query rates and the motion-feedback path live in :mod:`wamlab.models.being.inference`.

Deviations (stated in the notebook): no dropout (Table 2: 0.1); MiniLM / hashing text
features instead of DistilBERT; tokens per frame pooled (the paper does not say).

Deviation of the "cpu" preset (the expert's eyes): the prior's frames are pooled to 2 x 2
patch tokens (+ CLS), but the expert's current frame in ``O_q`` keeps the encoder's whole
8 x 8 grid (``query_pool``, 65 tokens, what RISE's backbone reads from the same encoder).
The push hand and the reach target depend on where the object lies in the image; through
5 pooled tokens of the weak cpu encoder the expert's upper-body actions along expert
trajectories on PushToMark are off by 0.42 (normalised L1; predicting the expert's mean:
0.65; the flow DiT: 0.22) and its base drifts 0.27 m sideways, with the 65 tokens 0.34 and
0.02 m at the same budget (``figures/bench/failure_diagnosis.json``).
The prior keeps its pooling: its cost grows with the square of its sequence.

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
Being-M0.7 App. A feeds the action expert the proprioceptive state (joint positions, velocities, gravity) and samples from noise; the cpu preset drops the state for half of the training samples
(``state_dropout``) and integrates the action ODE from the prior's mean (``noise_scale
= 0``) at inference, since a small head fed the state copies it and ignores its camera.
The "paper" preset keeps the paper's inputs and sampler.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.encoders.registry import get_encoder
from wamlab.encoders.text import MINILM_DIM, get_text_encoder
from wamlab.models.being import data as bd
from wamlab.models.being.config import BeingConfig
from wamlab.models.being.inference import BeingRuntime
from wamlab.models.common import action_target, fill_padded_actions, task_list
from wamlab.nn.attention import CapturableAttention, chunk_mask_from_flags
from wamlab.nn.embed import AdaLNModulation, TimestepEmbedder, modulate, sinusoidal_positions_1d
from wamlab.nn.flow import FlowMatching, clean_estimate, flow_loss
from wamlab.nn.mot import MoTBlock
from wamlab.nn.transformer import FeedForward
from wamlab.policy import Policy, register_policy
from wamlab.sim.motion import head_position_torch, local_vel_loss, traj_loss

__all__ = ["MODALITIES", "ActionExpert", "BeingPolicy", "PriorCache", "PriorWAM", "geometry_losses",
           "plan_features"]

MODALITIES = ("video", "motion")


def _zero_linear(d_in: int, d_out: int) -> nn.Linear:
    lin = nn.Linear(d_in, d_out)
    nn.init.zeros_(lin.weight)
    nn.init.zeros_(lin.bias)
    return lin


# ----------------------------------------------------------------------------------
# geometry losses (App. A.3)


def geometry_losses(m_hat_future: Tensor, m: Tensor, context: int, valid: Tensor) -> tuple[Tensor, Tensor]:
    """``(L_traj, L_local-vel)`` of a window (App. A.3), physical units.

    Args:
        m_hat_future: ``[B, F, 22]`` clean-motion estimate of the future frames.
        m: ``[B, T, 22]`` target window motion (its first ``context`` frames are the clean
            context, also the start of the g integration).
        valid: ``[B, T]`` bool ``b_t`` (motion available and frame not padded).

    ``L_traj`` averages ``||g(m_hat) - g(m)||`` over Omega_M (valid future frames), with
    ``m_hat = [m_C, m_hat_Q]`` decoded from frame 0. ``L_local-vel`` averages
    ``||dl(m_hat_t) - dl(m_t)||^2 / d_l`` over Omega_M^D = {t in Q: b_t and b_{t-1}},
    where the first future frame differences against the last context frame.
    """
    K = context
    full = torch.cat([m[:, :K], m_hat_future], dim=1)
    fut = torch.zeros_like(valid)
    fut[:, K:] = True
    l_traj = traj_loss(full, m, valid & fut)
    # frames K-1 .. T-1: every pair (t, t-1) with t in Q; frame K-1 only as the "previous"
    l_lv = local_vel_loss(full[:, K - 1:], m[:, K - 1:], valid[:, K - 1:])
    return l_traj, l_lv


def plan_features(m_full: Tensor, frac: Tensor) -> Tensor:
    """The plan's kinematics at fractional window frame ``frac [B]``: ``[B, 22]``.

    ``m_full [B, T, 22]`` (physical units, canonical at frame 0). Linear interpolation of
    the frame-local dims (:data:`~wamlab.models.being.data.LOCAL_DIMS`) and of the decoded
    head position g between the two frames around ``frac``; the layout of
    :func:`~wamlab.models.being.data.feedback_obs`.
    """
    T = m_full.shape[1]
    g = head_position_torch(m_full)  # [B, T, 3]
    local = m_full[..., list(bd.LOCAL_DIMS)]
    feat = torch.cat([local, g], dim=-1)  # [B, T, 22]
    f = frac.to(m_full.dtype).clamp(0, T - 1)
    i0 = f.floor().long().clamp(max=T - 1)
    i1 = (i0 + 1).clamp(max=T - 1)
    w = (f - i0.to(f.dtype)).unsqueeze(-1)
    b = torch.arange(m_full.shape[0], device=m_full.device)
    return (1 - w) * feat[b, i0] + w * feat[b, i1]


# ----------------------------------------------------------------------------------
# the prior world-action model (§3.3)


class PriorWAM(nn.Module):
    """Video-motion MoT prior: velocities of the future visual latents and motion.

    ``forward(z_in [B, T, P, D], m_in [B, T, 22], tau [B], *, video_valid [B, T],
    motion_valid [B, T], text=None, keep=()) -> (u_v [B, T, P, D], u_m [B, T, 22],
    hidden {l: [B, N, dim]}, key_valid [B, N])`` where ``N = T * P + T`` (video tokens,
    frame-major, then motion tokens) and ``hidden[l]`` is the sequence *before* one-based
    layer ``l`` for each ``l`` in ``keep``. Inputs are standardised; the first ``context``
    frames are clean, the rest noisy at ``tau``.
    """

    def __init__(self, c: BeingConfig) -> None:
        super().__init__()
        self.config = c
        d, P = c.prior_dim, c.tokens_per_frame
        self.context, self.window, self.P = c.context, c.window, P
        self.video_in = nn.Linear(c.latent_dim, d)
        self.motion_in = nn.Linear(c.motion_dim, d)
        self.register_buffer("time_pos", sinusoidal_positions_1d(c.window, d), persistent=False)
        self.slot_embed = nn.Parameter(torch.randn(P, d) * 0.02)
        self.type_embed = nn.Parameter(torch.randn(len(MODALITIES), d) * 0.02)
        self.time_embed = TimestepEmbedder(d)
        self.text_proj = (nn.Sequential(nn.LayerNorm(MINILM_DIM), nn.Linear(MINILM_DIM, d))
                          if c.text_encoder is not None else None)
        self.blocks = nn.ModuleList(
            MoTBlock(d, c.prior_heads, MODALITIES,
                     ffn_ratio={"video": c.video_ffn_ratio, "motion": c.motion_ffn_ratio},
                     cond_dim=d, context_dim=d if c.text_encoder is not None else None)
            for _ in range(c.prior_layers))
        self.final_norm = nn.ModuleDict({m: nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
                                         for m in MODALITIES})
        self.final_mod = nn.ModuleDict({m: AdaLNModulation(d, d, 2) for m in MODALITIES})
        self.video_out = _zero_linear(d, c.latent_dim)
        self.motion_out = _zero_linear(d, c.motion_dim)
        flags = torch.cat([(torch.arange(c.window) >= c.context).repeat_interleave(P),
                           torch.arange(c.window) >= c.context])
        self.register_buffer("is_future", flags, persistent=False)

    def attention_mask(self, video_valid: Tensor, motion_valid: Tensor) -> tuple[Tensor, Tensor]:
        """``(mask [B, N, N], key_valid [B, N])``: chunk mask AND key validity (True = may attend)."""
        key_valid = torch.cat([video_valid.repeat_interleave(self.P, dim=1), motion_valid], dim=1)
        chunk = chunk_mask_from_flags(self.is_future)
        return chunk.unsqueeze(0) & key_valid.unsqueeze(1), key_valid

    def forward(self, z_in: Tensor, m_in: Tensor, tau: Tensor, *, video_valid: Tensor,
                motion_valid: Tensor, text: tuple[Tensor, Tensor] | None = None,
                keep: Sequence[int] = (), return_probs: bool = False):
        B, T, P, _ = z_in.shape
        if T != self.window or P != self.P:
            raise ValueError(f"prior: latents must be [B, {self.window}, {self.P}, D], got {tuple(z_in.shape)}")
        pos = self.time_pos.to(z_in.dtype)
        hv = self.video_in(z_in) + pos[None, :, None] + self.slot_embed + self.type_embed[0]
        hm = self.motion_in(m_in) + pos[None] + self.type_embed[1]
        xs = {"video": hv.flatten(1, 2), "motion": hm}
        cond = self.time_embed(tau)
        mask, key_valid = self.attention_mask(video_valid, motion_valid)
        ctx = ctx_mask = None
        if self.text_proj is not None:
            if text is None:
                raise ValueError("prior: built with a text encoder, pass text=(features, mask)")
            ctx, ctx_mask = self.text_proj(text[0].to(hv.dtype)), text[1]
        hidden: dict[int, Tensor] = {}
        probs = []
        keep = set(keep)
        for i, blk in enumerate(self.blocks, start=1):
            if i in keep:
                hidden[i] = torch.cat([xs["video"], xs["motion"]], dim=1)
            out = blk(xs, cond=cond, mask=mask, context=ctx, context_mask=ctx_mask,
                      return_probs=return_probs)
            if return_probs:
                out, p = out
                probs.append(p["self"])
            xs = out
        outs = {}
        for m in MODALITIES:
            shift, scale = self.final_mod[m](cond)
            outs[m] = modulate(self.final_norm[m](xs[m]), shift, scale)
        u_v = self.video_out(outs["video"]).unflatten(1, (T, P))
        u_m = self.motion_out(outs["motion"])
        if return_probs:
            return u_v, u_m, hidden, key_valid, probs
        return u_v, u_m, hidden, key_valid


# ----------------------------------------------------------------------------------
# the action expert (§3.3, App. A.4)


class ExpertAttention(CapturableAttention):
    """Action queries over ``[prior states, action tokens, observation tokens]``.

    The prior's states ``H [B, N, prior_dim]`` enter through their own LayerNorm and
    key/value projections (:meth:`prior_kv`), the observation tokens through theirs
    (:meth:`obs_kv`); both results are per-layer caches. Output ``[B, H, dim]``.
    """

    def __init__(self, dim: int, heads: int, prior_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)  # the action tokens' q, k, v in one product
        self.proj = nn.Linear(dim, dim)
        self.prior_norm = nn.LayerNorm(prior_dim, eps=1e-6)
        self.prior_k, self.prior_v = nn.Linear(prior_dim, dim), nn.Linear(prior_dim, dim)
        self.obs_k, self.obs_v = nn.Linear(dim, dim), nn.Linear(dim, dim)

    def _heads(self, t: Tensor) -> Tensor:
        return t.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)

    def prior_kv(self, h: Tensor) -> tuple[Tensor, Tensor]:
        h = self.prior_norm(h)
        return self._heads(self.prior_k(h)), self._heads(self.prior_v(h))

    def obs_kv(self, o: Tensor) -> tuple[Tensor, Tensor]:
        return self._heads(self.obs_k(o)), self._heads(self.obs_v(o))

    def forward(self, h: Tensor, prior: tuple[Tensor, Tensor], obs: Sequence[tuple[Tensor, Tensor]],
                key_mask: Tensor) -> Tensor:
        """``obs``: K/V pairs of observation token groups, appended in order."""
        q, k_a, v_a = (self._heads(t) for t in self.qkv(h).chunk(3, dim=-1))
        k = torch.cat([prior[0], k_a, *(o[0] for o in obs)], dim=2)
        v = torch.cat([prior[1], v_a, *(o[1] for o in obs)], dim=2)
        out, _ = self._attend(q, k, v, key_mask, None, False)
        return self.proj(out.transpose(1, 2).flatten(2))


class ExpertBlock(nn.Module):
    """adaLN-Zero block of the expert: attention over the joint keys, then an FFN."""

    def __init__(self, dim: int, heads: int, ffn_ratio: float, prior_dim: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.attn = ExpertAttention(dim, heads, prior_dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.ffn = FeedForward(dim, ffn_ratio)
        self.adaLN = AdaLNModulation(dim, dim, 6)

    def forward(self, a: Tensor, mod: Sequence[Tensor], prior, obs, key_mask: Tensor) -> Tensor:
        """``mod``: this block's six adaLN vectors (``self.adaLN(cond)``)."""
        s1, c1, g1, s2, c2, g2 = mod
        a = a + g1.unsqueeze(1) * self.attn(modulate(self.norm1(a), s1, c1), prior, obs, key_mask)
        return a + g2.unsqueeze(1) * self.ffn(modulate(self.norm2(a), s2, c2))


class ActionExpert(nn.Module):
    """Future-conditioned flow transformer over the noisy action chunk (§3.3).

    Observation tokens ``O_q`` (:meth:`obs_tokens`): ``Pq`` current-latent tokens
    (``config.query_tokens``: the current frame pooled to ``query_grid``), one
    proprioception token, one progress token and (``motion_feedback``) one motion
    feedback token; each with a learned type embedding.
    """

    def __init__(self, c: BeingConfig) -> None:
        super().__init__()
        d = c.expert_dim
        self.config = c
        self.action_in = nn.Linear(c.action_dim, d)
        self.action_pos = nn.Parameter(torch.randn(c.chunk_size, d) * 0.02)
        self.time_embed = TimestepEmbedder(d)
        self.latent_in = nn.Linear(c.latent_dim, d)
        self.slot_embed = nn.Parameter(torch.randn(c.query_tokens, d) * 0.02)
        self.state_in = nn.Linear(c.state_dim, d)
        self.progress_in = nn.Linear(1, d)
        self.feedback_in = nn.Linear(2 * bd.FEEDBACK_DIM, d) if c.motion_feedback else None
        self.type_embed = nn.Parameter(torch.randn(4, d) * 0.02)
        self.blocks = nn.ModuleList(ExpertBlock(d, c.expert_heads, c.expert_ffn_ratio, c.prior_dim)
                                    for _ in range(c.expert_layers))
        self.final_norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)
        self.final_mod = AdaLNModulation(d, d, 2)
        self.out = _zero_linear(d, c.action_dim)

    def obs_tokens(self, latent: Tensor, state: Tensor, progress: Tensor) -> Tensor:
        """``[B, Pq + 2, dim]`` from the current latent ``[B, Pq, D]`` (standardised), state
        ``[B, S]`` and progress ``[B]``."""
        toks = [self.latent_in(latent) + self.slot_embed + self.type_embed[0],
                (self.state_in(state) + self.type_embed[1]).unsqueeze(1),
                (self.progress_in(progress.unsqueeze(-1).to(state.dtype)) + self.type_embed[2]).unsqueeze(1)]
        return torch.cat(toks, dim=1)

    def feedback_token(self, feedback: Tensor) -> Tensor:
        """``[B, 1, dim]`` motion-feedback token from ``[B, 2 * 22]`` (observed, observed - plan)."""
        if self.feedback_in is None:
            raise ValueError("expert: built without motion_feedback")
        return (self.feedback_in(feedback) + self.type_embed[3]).unsqueeze(1)

    def prior_kv(self, hidden: Sequence[Tensor]) -> list[tuple[Tensor, Tensor]]:
        """Per-layer K/V of the connected prior states (the cache of one flow step)."""
        return [blk.attn.prior_kv(h) for blk, h in zip(self.blocks, hidden)]

    def obs_kv(self, obs: Tensor) -> list[tuple[Tensor, Tensor]]:
        """Per-layer K/V of observation tokens ``[B, O, dim]``."""
        return [blk.attn.obs_kv(obs) for blk in self.blocks]

    def conditions(self, tau: Tensor) -> tuple[list[tuple[Tensor, ...]], tuple[Tensor, Tensor]]:
        """adaLN vectors of every block and of the output layer at flow time ``tau [B]``."""
        cond = self.time_embed(tau)
        return [blk.adaLN(cond) for blk in self.blocks], self.final_mod(cond)

    @staticmethod
    def key_mask(prior_valid: Tensor, n_action: int, n_obs: int) -> Tensor:
        """``[B, 1, 1, N + H + O]`` key mask: invalid prior tokens are never attended."""
        B = prior_valid.shape[0]
        rest = torch.ones(B, n_action + n_obs, dtype=torch.bool, device=prior_valid.device)
        return torch.cat([prior_valid, rest], dim=1)[:, None, None, :]

    def forward(self, a_tau: Tensor, tau: Tensor, prior_kv: Sequence[tuple[Tensor, Tensor]],
                obs_kv: Sequence[Sequence[tuple[Tensor, Tensor]]], key_mask: Tensor,
                conditions: tuple | None = None) -> Tensor:
        """``u_hat [B, H, A]``. ``obs_kv[j]``: the K/V pairs of layer j's observation groups;
        ``conditions``: precomputed :meth:`conditions` of ``tau`` (inference caches them)."""
        x = self.action_in(a_tau) + self.action_pos
        mods, (shift, scale) = conditions if conditions is not None else self.conditions(tau)
        for blk, mod, pkv, okv in zip(self.blocks, mods, prior_kv, obs_kv):
            x = blk(x, mod, pkv, okv, key_mask)
        return self.out(modulate(self.final_norm(x), shift, scale))


# ----------------------------------------------------------------------------------
# the policy


@dataclass
class PriorCache:
    """One prior rollout kept for the expert (App. A.5).

    ``kv[n]``: per expert layer the K/V of the connected prior states at step ``n``
    (tau_n); ``plans[n]``: the step's clean-motion estimate ``[B, T, 22]`` (physical units,
    context frames clean); ``key_valid [B, N]``; ``latents [B, T, P, D]`` and ``motion
    [B, T, 22]``: the final sample (standardised latents, physical motion);
    ``conditions[n]``: the expert's adaLN vectors at tau_n, filled on first use.
    """

    kv: list[list[tuple[Tensor, Tensor]]]
    plans: list[Tensor]
    key_valid: Tensor
    latents: Tensor
    motion: Tensor
    conditions: list | None = None


@register_policy("being")
class BeingPolicy(Policy):
    """Being-M0.7 (see the module docstring). ``forward`` trains the config's ``stage``."""

    config_class = BeingConfig

    @classmethod
    def prepare_data(cls, request: Any) -> Any:
        """``wamlab train``'s prepare hook (``wamlab.prepare``): a collected dataset -> this
        policy, its training and held-out data (:func:`wamlab.models.being.prepare.prepare_data`)."""
        # lazy: the data side (wamlab.data, pyarrow) is not needed to build the policy (`wamlab list policies`)
        from wamlab.models.being.prepare import prepare_data

        return prepare_data(request)

    def __init__(self, config: BeingConfig) -> None:
        super().__init__(config)
        c = config
        self.prior = PriorWAM(c)
        self.expert = ActionExpert(c)
        # the start of both ODEs at inference (future latents / motion, and the actions)
        self.flow = FlowMatching(num_steps=c.num_inference_steps, noise_scale=c.noise_scale)
        self.layers = c.layers_connected
        D = c.latent_dim
        self.register_buffer("latent_mean", torch.zeros(D))
        self.register_buffer("latent_std", torch.ones(D))
        self.register_buffer("motion_mean", torch.zeros(c.motion_dim))
        self.register_buffer("motion_std", torch.ones(c.motion_dim))
        if c.freeze_prior:
            for p in self.prior.parameters():
                p.requires_grad_(False)
        self._text = None
        self._encoder = None
        self.runtime = BeingRuntime(self)

    # -- frozen helpers (never in the state dict)
    def text_features(self, tasks: Any, batch: int) -> tuple[Tensor, Tensor] | None:
        if self.config.text_encoder is None:
            return None
        if self._text is None:
            self._text = get_text_encoder(self.config.text_encoder)
        feats, mask = self._text.encode_tokens(task_list(tasks, batch))
        return feats.to(self.device), mask.to(self.device)

    def visual_encoder(self) -> nn.Module:
        """The frozen visual tokenizer, loaded from the encoder cache on first use (never
        trained here: a missing one raises ``EncoderNotTrainedError`` naming the command that
        builds it; ``wamlab train being`` builds it in its prepare step). Loaded outside
        inference mode, so that its weights are ordinary tensors whatever the caller's mode."""
        if self._encoder is None:
            with torch.inference_mode(False), torch.enable_grad():
                self._encoder = get_encoder(self.config.encoder, self.config.encoder_preset)
        return self._encoder

    def set_stats(self, latent_mean, latent_std, motion_mean, motion_std) -> None:
        """Standardisation stats of the latents ``[D]`` and of window motion ``[22]``."""
        for name, v in (("latent_mean", latent_mean), ("latent_std", latent_std),
                        ("motion_mean", motion_mean), ("motion_std", motion_std)):
            t = torch.as_tensor(v, dtype=torch.float32).reshape(getattr(self, name).shape)
            if name.endswith("std"):
                t = t.clamp(min=1e-3)
            getattr(self, name).copy_(t)

    def std_latent(self, z: Tensor) -> Tensor:
        return (z - self.latent_mean) / self.latent_std

    def std_motion(self, m: Tensor) -> Tensor:
        return (m - self.motion_mean) / self.motion_std

    def raw_motion(self, m: Tensor) -> Tensor:
        return m * self.motion_std + self.motion_mean

    # -- batch contract
    def frozen_encoders(self) -> tuple[tuple[str, str], ...]:
        return ((self.config.encoder, self.config.encoder_preset),)

    def input_keys(self) -> list[str]:
        return [keys.OBS_STATE, keys.image_key("head"), keys.OBS_MOTION, keys.TASK]

    def target_keys(self) -> list[str]:
        out = [bd.WINDOW_LATENTS, bd.WINDOW_MOTION, bd.WINDOW_PAD, keys.MASK_VIDEO, keys.MASK_MOTION]
        if self.config.stage == "posttrain":
            out += [keys.ACTION, bd.QUERY_LATENT, bd.QUERY_OFFSET, bd.PROGRESS, bd.FEEDBACK]
        return out

    def check_batch(self, batch: Mapping[str, Any], *, training: bool = True) -> None:
        need = self.target_keys() + [keys.TASK] if training else self.input_keys()
        if training and self.config.stage == "posttrain":
            need.append(keys.OBS_STATE)
        for key in need:
            if key not in batch:
                raise KeyError(f"being: batch has no key {key!r} (it has: {sorted(batch)})")

    # -- training
    def prior_inputs(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """Standardised, masked window tensors of a batch (missing modalities zeroed)."""
        dev = self.device
        z = batch[bd.WINDOW_LATENTS].to(dev, torch.float32)
        m_raw = batch[bd.WINDOW_MOTION].to(dev, torch.float32)
        pad = batch[bd.WINDOW_PAD].to(dev, torch.bool)
        vmask = batch[keys.MASK_VIDEO].to(dev, torch.bool).reshape(-1, 1)
        mmask = batch[keys.MASK_MOTION].to(dev, torch.bool).reshape(-1, 1)
        video_valid, motion_valid = ~pad & vmask, ~pad & mmask
        z = torch.where(vmask[..., None, None], self.std_latent(z), torch.zeros_like(z))
        m = torch.where(mmask[..., None], self.std_motion(m_raw), torch.zeros_like(m_raw))
        m_raw = torch.where(mmask[..., None], m_raw, torch.zeros_like(m_raw))
        return {"z": z, "m": m, "m_raw": m_raw, "video_valid": video_valid, "motion_valid": motion_valid}

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        c = self.config
        K = c.context
        x = self.prior_inputs(batch)
        z, m, B = x["z"], x["m"], x["z"].shape[0]
        posttrain = c.stage == "posttrain"
        # §3.4: one tau ~ U(0, 1) per sample for the future latents, the motion and (post-
        # training) the action chunk; the context frames stay clean
        clean = {"video": z[:, K:], "motion": m[:, K:]}
        if posttrain:
            target, pad = action_target(batch, c, self.device, self.name)
            clean["action"] = fill_padded_actions(target, pad)
        noisy, tau, _, target_velocity = self.flow.noisy_streams(clean)
        z_in = torch.cat([z[:, :K], noisy["video"]], dim=1)
        m_in = torch.cat([m[:, :K], noisy["motion"]], dim=1)
        text = self.text_features(batch[keys.TASK], B)
        u_v, u_m, hidden, key_valid = self.prior(
            z_in, m_in, tau, video_valid=x["video_valid"], motion_valid=x["motion_valid"], text=text,
            keep=self.layers if posttrain else ())
        l_v = flow_loss(u_v[:, K:], target_velocity["video"], x["video_valid"][:, K:])
        l_m = flow_loss(u_m[:, K:], target_velocity["motion"], x["motion_valid"][:, K:])
        m_hat = self.raw_motion(clean_estimate(m_in[:, K:], tau, u_m[:, K:]))
        l_traj, l_lv = geometry_losses(m_hat, x["m_raw"], K, x["motion_valid"])
        geom = c.lambda_traj * l_traj + c.lambda_local_vel * l_lv
        loss = l_v + l_m
        if not posttrain or c.geom_in_posttrain:
            loss = loss + geom
        metrics = {"video": float(l_v.detach()), "motion": float(l_m.detach()),
                   "traj": float(l_traj.detach()), "local_vel": float(l_lv.detach()),
                   "geom": float(geom.detach())}
        if posttrain:
            plan = torch.cat([x["m_raw"][:, :K], m_hat], dim=1).detach()
            l_a = self._action_loss(batch, hidden, key_valid, tau, plan, noisy["action"], target_velocity["action"],
                                    pad)
            loss = loss + c.lambda_action * l_a
            metrics["action"] = float(l_a.detach())
        metrics["loss"] = float(loss.detach())
        return loss, metrics

    def query_obs(self, latent: Tensor, state: Tensor, progress: Tensor, feedback: Tensor | None,
                  plan: Tensor | None, offset: Tensor | None) -> Tensor:
        """Observation tokens ``O_q`` ``[B, O, dim]``; the feedback token (last) compares the
        observed kinematics with the plan's at the query time (§3.4 motion-level feedback)."""
        obs = self.expert.obs_tokens(self.std_latent(latent), state, progress)
        if not self.config.motion_feedback:
            return obs
        return torch.cat([obs, self.expert.feedback_token(self.feedback_features(feedback, plan, offset))], 1)

    def feedback_features(self, feedback: Tensor, plan: Tensor, offset: Tensor) -> Tensor:
        """``[B, 44]``: observed kinematics ``[B, 22]`` and their deviation from ``plan
        [B, T, 22]`` at the query time ``offset`` control steps after the last context frame."""
        frac = (self.config.context - 1) + offset.to(plan.dtype) / self.config.decimation
        return torch.cat([feedback, feedback - plan_features(plan, frac)], dim=-1)

    def _action_loss(self, batch, hidden: Mapping[int, Tensor], key_valid: Tensor, tau: Tensor, plan: Tensor,
                     a_tau: Tensor, target_velocity: Tensor, pad: Tensor | None) -> Tensor:
        """``L_A``: the expert's velocity on the noisy chunk ``a_tau`` at the prior's ``tau``,
        reading the prior's states ``H(tau)`` of the connected layers."""
        dev = self.device
        states = [hidden[l] for l in self.layers]
        if self.config.freeze_prior:
            states = [h.detach() for h in states]
        obs = self.query_obs(batch[bd.QUERY_LATENT].to(dev, torch.float32),
                             batch[keys.OBS_STATE].to(dev, torch.float32).reshape(a_tau.shape[0], -1),
                             batch[bd.PROGRESS].to(dev, torch.float32),
                             batch[bd.FEEDBACK].to(dev, torch.float32), plan,
                             batch[bd.QUERY_OFFSET].to(dev, torch.float32))
        mask = self.expert.key_mask(key_valid, a_tau.shape[1], obs.shape[1])
        u = self.expert(a_tau, tau, self.expert.prior_kv(states), [[kv] for kv in self.expert.obs_kv(obs)],
                        mask)
        amask = None if pad is None else ~pad
        if batch.get(keys.MASK_ACTION) is not None:
            has = batch[keys.MASK_ACTION].to(dev, torch.bool).reshape(-1, 1)
            amask = has.expand(-1, a_tau.shape[1]) if amask is None else amask & has
        return flow_loss(u, target_velocity, amask)

    # -- inference (App. A.5)
    @torch.inference_mode()
    def prior_rollout(self, z_ctx: Tensor, m_ctx_raw: Tensor, tasks: Any, *,
                      generator: torch.Generator | None = None, noise: tuple[Tensor, Tensor] | None = None,
                      ) -> PriorCache:
        """N Euler steps of the prior from ``(z_C, m_C)``, keeping the per-step caches.

        ``z_ctx [B, K, P, D]`` raw latents, ``m_ctx_raw [B, K, 22]`` physical motion of the
        context (window-canonical).
        """
        c = self.config
        K, F = c.context, c.future
        B = z_ctx.shape[0]
        dev = self.device
        z_c, m_c = self.std_latent(z_ctx.to(dev)), self.std_motion(m_ctx_raw.to(dev))
        m_ctx = m_ctx_raw.to(dev)
        shapes = {"video": (B, F, *z_c.shape[2:]), "motion": (B, F, c.motion_dim)}
        given = None if noise is None else {"video": noise[0].to(dev), "motion": noise[1].to(dev)}
        valid = torch.ones(B, K + F, dtype=torch.bool, device=dev)
        text = self.text_features(tasks, B)
        kv, plans = [], []
        prior_pass = {}  # the hidden states and key validity of the current step's prior pass

        def velocity(state: dict[str, Tensor], tau: Tensor, step: int) -> dict[str, Tensor]:
            u_v, u_m, hidden, key_valid = self.prior(
                torch.cat([z_c, state["video"]], 1), torch.cat([m_c, state["motion"]], 1), tau,
                video_valid=valid, motion_valid=valid, text=text, keep=self.layers)
            prior_pass.update(hidden=hidden, key_valid=key_valid)
            return {"video": u_v[:, K:], "motion": u_m[:, K:]}

        def keep_step(step: int, tau: Tensor, state: dict[str, Tensor], u_hat: dict[str, Tensor]) -> None:
            # App. A.5: the expert-side K/V of H_n and the step's clean-motion estimate (the plan)
            kv.append(self.expert.prior_kv([prior_pass["hidden"][l] for l in self.layers]))
            plans.append(torch.cat([m_ctx, self.raw_motion(clean_estimate(state["motion"], tau, u_hat["motion"]))],
                                   dim=1))

        future = self.flow.sample_streams(velocity, shapes, device=dev, generator=generator, noise=given,
                                          callback=keep_step)
        return PriorCache(kv=kv, plans=plans, key_valid=prior_pass["key_valid"],
                          latents=torch.cat([z_c, future["video"]], 1),
                          motion=torch.cat([m_ctx, self.raw_motion(future["motion"])], 1))

    @torch.inference_mode()
    def expert_rollout(self, cache: PriorCache, latent: Tensor, state: Tensor, progress: Tensor,
                       feedback: Tensor | None, offset: Tensor, *, generator: torch.Generator | None = None,
                       noise: Tensor | None = None) -> Tensor:
        """The action chunk ``[B, H, A]``: N Euler steps, step n reading ``cache.kv[n]``.

        Per query the static observation tokens are projected once; the feedback token of
        step n compares the observation with that step's plan (as in training, where the
        plan is the clean estimate at the training tau). The adaLN vectors of the N
        times are computed once per cache.
        """
        c = self.config
        dev = self.device
        B = latent.shape[0]
        N = c.num_inference_steps
        obs = self.expert.obs_tokens(self.std_latent(latent.to(dev)), state.to(dev), progress.to(dev))
        static = self.expert.obs_kv(obs)  # [layer] (k, v)
        n_obs = obs.shape[1]
        fb_kv = None
        if c.motion_feedback:
            plans = torch.stack(cache.plans)  # [N, B, T, 22]
            fb = self.feedback_features(feedback.to(dev).repeat(N, 1), plans.flatten(0, 1),
                                        offset.to(dev).repeat(N))
            fb_kv = self.expert.obs_kv(self.expert.feedback_token(fb))  # [layer] (k, v) of [N*B, 1]
            n_obs += 1
        if cache.conditions is None:
            cache.conditions = [None] * N
        mask = self.expert.key_mask(cache.key_valid, c.chunk_size, n_obs)

        def velocity(state: dict[str, Tensor], tau: Tensor, step: int) -> dict[str, Tensor]:
            if cache.conditions[step] is None:
                cache.conditions[step] = self.expert.conditions(tau)
            if fb_kv is None:
                okv = [[kv] for kv in static]
            else:
                okv = [[s_kv, (fk[step * B:(step + 1) * B], fv[step * B:(step + 1) * B])]
                       for s_kv, (fk, fv) in zip(static, fb_kv)]
            return {"action": self.expert(state["action"], tau, cache.kv[step], okv, mask, cache.conditions[step])}

        given = None if noise is None else {"action": noise.to(dev)}
        return self.flow.sample_streams(velocity, {"action": (B, c.chunk_size, c.action_dim)}, device=dev,
                                        generator=generator, noise=given)["action"]

    def predict_action_chunk(self, obs: Mapping[str, Any], *, generator: torch.Generator | None = None
                             ) -> Tensor:
        """Closed-loop chunk through the cached-prior runtime (:mod:`.inference`)."""
        return self.runtime.query(obs, generator=generator)

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any]) -> Tensor:
        self.runtime.observe(obs)
        return super().select_action(obs)

    def reset(self) -> None:
        super().reset()
        self.runtime.reset()
