"""RISE: responsibility-induced specialized experts (Kee et al.), registered as ``"rise"``.

Read top to bottom; section / equation numbers are the paper's.

1. **Shared backbone** (Sec. IV-A, Eq. 8, :class:`RISEBackbone`): ``z_t = f_VLM(l, o_t)``.
   GR00T-N1.5's Eagle VLM is replaced by frozen image tokens (the ``semantic`` encoder of
   :mod:`wamlab.encoders.registry`, CLS + 64 patch tokens of the 64 px head camera,
   never trained here and kept out of the state dict) and the instruction's MiniLM token
   features (:func:`wamlab.encoders.text.get_text_encoder`), each projected to the model
   width with a learned type embedding, then ``n_backbone_layers`` trainable
   self-attention blocks. ``vision="conv"`` swaps the frozen encoder for a small
   trainable conv grid (tests). The constructor loads the encoder from its cache and
   never trains it (:func:`frozen_encoder`); in training the tokens come precomputed in
   the batch (``observation.features.semantic.<cam>``, cached once per dataset by
   :mod:`wamlab.models.rise.prepare`), so the frozen ViT runs only at inference.
2. **M DiT experts** (Eq. 9): ``M`` copies of the GR00T-style
   :class:`~wamlab.models.dit.FlowActionHead`; expert ``i`` maps
   ``(z_t, u^tau, q_t, tau)`` to a velocity. ``z_t`` is its cross-attention context and the
   proprioception ``q_t`` (``observation.state``, one token) the sequence prefix.
3. **Meta-controller** (Eq. 10, :class:`MetaController`): masked mean of ``z_t`` -> MLP
   -> softmax, ``g_t`` on the simplex (its last layer starts at zero: uniform gates).
4. **Mixed vector field** (Eq. 11): ``v_mix = sum_i g^(i) v^(i)``.
5. **Sampling** (Eq. 12): K = 4 forward-Euler steps of the mixed field from noise. RISE
   writes pi0's time (``tau' = 0`` noise, ``u^{tau'+1/K} = u^{tau'} + v_mix / K`` with
   ``v = u - eps``); wamlab's flow convention (:mod:`wamlab.nn.flow`: ``tau = 1 - tau'``,
   velocity ``eps - u = -v``, ``x <- x - u_hat dtau``) is the same integration step by
   step, so the experts are trained and sampled in wamlab's convention and
   :func:`rise_euler_reference` (Eq. 12 literally, used by the tests) converts at the
   boundary.
6. **Training** (Sec. IV-B, :mod:`wamlab.models.rise.losses`): ``tau`` from RISE's
   ``xi ~ Beta(1.5, 1)``, ``tau' = s (1 - xi)``, ``s = 0.999`` (``sample_time("beta")`` is
   exactly that mapped to wamlab's time); per-expert losses (Eq. 13), sparsemax
   responsibilities with the gradient stopped (Eq. 14), the responsibility-weighted
   expert loss (Eq. 15) and the meta-controller cross-entropy (Eq. 16); during the first
   ``warmup_steps`` optimizer steps the energy pseudo-responsibility (Eq. 17) replaces
   ``r`` (Eq. 18-19) and the KL alignment (Eq. 20) is added (Eq. 21); afterwards Eq. 22.
   The step count is a buffer (``train_step``, saved in checkpoints, so a resumed run
   switches phase at the same step). ``training_mode`` selects the ablations of Sec. V-D.
7. **Hierarchical interface** (Eq. 5-7): the action is the sim's ``"joint"`` VLA action,
   upper-body joint targets + hand closures + locomotion command (vx, vy, yaw rate); the
   lower-body targets come from the sim's whole-body controller (``wamlab.sim.wbc``).

The energy statistics of Eq. 17 (dataset-level centres and scales) are fitted by
:meth:`RISEPolicy.prepare`, which :func:`wamlab.train.train` calls before the first step.

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
RISE (Sec. III) conditions the experts on the proprioceptive state s_t^pro and samples from noise; the cpu preset drops the state for half of the training samples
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
from wamlab.encoders.registry import EncoderNotTrainedError, get_encoder
from wamlab.models.common import action_target, batch_size, current_frame, fill_padded_actions
from wamlab.models.dit import FlowActionHead, ObservationTokenizer
from wamlab.models.rise.config import RISEConfig
from wamlab.models.rise.losses import (
    EnergyStats,
    energy_pseudo_responsibility,
    fit_energy_stats,
    per_expert_losses,
    rise_objective,
)
from wamlab.nn.attention import key_padding_mask
from wamlab.nn.flow import FlowMatching, flow_loss, from_pi0_time, to_pi0_velocity
from wamlab.nn.transformer import TransformerBlock
from wamlab.policy import Policy, register_policy

__all__ = ["MetaController", "RISEBackbone", "RISEPolicy", "frozen_encoder", "rise_euler_reference"]


# ----------------------------------------------------------------------------------
# backbone (Eq. 8)


def frozen_encoder(config: RISEConfig) -> nn.Module:
    """The frozen ``semantic`` encoder of ``config.encoder_preset`` from the encoder cache.

    Never trains one: a missing encoder raises ``EncoderNotTrainedError`` (a
    ``FileNotFoundError``) saying how to build it -- ``wamlab train rise`` does in its
    prepare step (:mod:`wamlab.models.rise.prepare`).
    """
    try:
        return get_encoder("semantic", config.encoder_preset, train_if_missing=False)
    except EncoderNotTrainedError as exc:
        raise EncoderNotTrainedError(
            f"rise: its frozen image encoder is not trained yet ({exc}); `wamlab train rise --data DIR` "
            f"trains it in its prepare step") from None


class RISEBackbone(nn.Module):
    """Observation + instruction -> ``(z [B, N, dim], valid [B, N] | None)`` (Eq. 8)."""

    def __init__(self, config: RISEConfig) -> None:
        super().__init__()
        c = config
        self.config = c
        conv = c.vision == "conv"
        self.tokenizer = ObservationTokenizer(
            c.dim, cameras=c.cameras if conv else (), state_dim=0, image_size=c.image_size,
            vision_width=c.vision_width, text_encoder=c.text_encoder)
        self._frozen: list[nn.Module] = []  # the frozen encoder, outside the module tree
        if not conv and c.cameras:
            enc = frozen_encoder(c)
            self._frozen.append(enc)
            n_tok = 1 + int(enc.grid_size) ** 2
            self.image_proj = nn.Linear(int(enc.embed_dim), c.dim)
            self.image_pos = nn.Parameter(torch.randn(n_tok, c.dim) * 0.02)
            self.camera_embed = nn.Parameter(torch.randn(len(c.cameras), c.dim) * 0.02)
        else:
            self.image_proj = None
        self.blocks = nn.ModuleList(TransformerBlock(c.dim, c.n_heads, c.ffn_ratio)
                                    for _ in range(c.n_backbone_layers))
        self.norm = nn.LayerNorm(c.dim)

    @property
    def frozen_encoder(self) -> nn.Module | None:
        return self._frozen[0] if self._frozen else None

    def image_tokens(self, obs: Mapping[str, Any]) -> Tensor | None:
        c = self.config
        if not c.cameras:
            return None
        if self.image_proj is None:
            return self.tokenizer.image_tokens(obs)
        # lazy: wamlab.prepare pulls the data side (pyarrow), not needed to build the policy
        from wamlab.prepare import feature_key

        w = self.image_proj.weight
        out = []
        for i, cam in enumerate(c.cameras):
            fk = feature_key("semantic", cam)
            if fk in obs:  # precomputed by the prepare step (wamlab.prepare.frame_features)
                feats = obs[fk]
                feats = (feats[:, -1] if feats.ndim == 4 else feats).to(w.device)
            else:
                enc = self.frozen_encoder.to(w.device)
                img = current_frame(obs[keys.image_key(cam)], 3).to(w.device)
                with torch.no_grad():
                    feats = enc(img)  # [B, 1 + N, D], frozen
            out.append(self.image_proj(feats.to(w.dtype)) + self.image_pos + self.camera_embed[i])
        return torch.cat(out, dim=1)

    def forward(self, obs: Mapping[str, Any], batch: int) -> tuple[Tensor, Tensor | None]:
        parts: list[tuple[Tensor, Tensor | None]] = []
        img = self.image_tokens(obs)
        if img is not None:
            parts.append((img, None))
        if self.config.text_encoder is not None:
            parts.append(self.tokenizer.text_tokens(obs, batch))
        if not parts:
            raise ValueError("rise: the backbone needs a camera or an instruction (text_encoder)")
        z = torch.cat([t for t, _ in parts], dim=1)
        valid = None
        if any(m is not None for _, m in parts):
            valid = torch.cat([m if m is not None else torch.ones(t.shape[:2], dtype=torch.bool, device=t.device)
                               for t, m in parts], dim=1)
        mask = None if valid is None else key_padding_mask(valid)
        for blk in self.blocks:
            z = blk(z, mask=mask)
        return self.norm(z), valid


# ----------------------------------------------------------------------------------
# meta-controller (Eq. 10)


class MetaController(nn.Module):
    """``g_t = f_meta(z_t)``: masked mean of the backbone tokens -> MLP -> logits ``[B, M]``."""

    def __init__(self, dim: int, hidden: int, n_experts: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, n_experts))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, z: Tensor, valid: Tensor | None = None) -> Tensor:
        if valid is None:
            pooled = z.mean(dim=1)
        else:
            w = valid.to(z.dtype).unsqueeze(-1)
            pooled = (z * w).sum(1) / w.sum(1).clamp_min(1.0)
        return self.net(pooled)


# ----------------------------------------------------------------------------------
# Eq. 12 in RISE's own convention (the reference the tests compare against)


def rise_euler_reference(expert_velocities_pi0, gate: Tensor, noise: Tensor, num_steps: int) -> Tensor:
    """Eq. 11-12 literally, in pi0 / RISE time: ``u^{tau_{k+1}} = u^{tau_k} + v_mix / K``.

    ``expert_velocities_pi0(u, tau_pi0) -> [M, B, H, A]`` are the experts' velocities in
    RISE's convention (``u - eps``), ``tau_pi0 = k / K`` (0 = noise); ``gate [B, M]``.
    """
    u = noise
    for k in range(num_steps):
        tau = torch.full((noise.shape[0],), k / num_steps, dtype=noise.dtype, device=noise.device)
        v = expert_velocities_pi0(u, tau)
        v_mix = torch.einsum("bm,mbha->bha", gate, v)
        u = u + v_mix / num_steps
    return u


# ----------------------------------------------------------------------------------
# the policy


@register_policy("rise")
class RISEPolicy(Policy):
    """Multi-expert flow-matching VLA head with a meta-controller (see the module docstring)."""

    config_class = RISEConfig

    @classmethod
    def prepare_data(cls, request: Any) -> Any:
        """``wamlab train``'s prepare hook (``wamlab.prepare``): a collected dataset -> this
        policy, its training and held-out data (:func:`wamlab.models.rise.prepare.prepare_data`)."""
        # lazy: the data side (wamlab.data, pyarrow) is not needed to build the policy (`wamlab list policies`)
        from wamlab.models.rise.prepare import prepare_data

        return prepare_data(request)

    def __init__(self, config: RISEConfig) -> None:
        super().__init__(config)
        c = config
        self.backbone = RISEBackbone(c)
        self.state_proj = nn.Linear(c.state_dim, c.dim) if c.state_dim > 0 else None
        self.experts = nn.ModuleList(
            FlowActionHead(c.action_dim, c.chunk_size, c.dim, c.n_expert_layers, c.n_heads, c.ffn_ratio,
                           context_dim=c.dim, cross_every=2 if c.interleave else 1)
            for _ in range(c.n_experts))
        self.meta = MetaController(c.dim, c.meta_hidden, c.n_experts)
        self.flow = FlowMatching(schedule="beta", alpha=c.time_alpha, beta=c.time_beta, s=c.time_s,
                                 num_steps=c.num_inference_steps, noise_scale=c.noise_scale)
        u0, u1 = c.upper_dims
        l0, l1 = c.lower_dims
        self.upper, self.lower = slice(u0, u1), slice(l0, l1)
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        self.register_buffer("energy_mu_upper", torch.zeros(u1 - u0))
        self.register_buffer("energy_mu_lower", torch.zeros(l1 - l0))
        self.register_buffer("energy_sigma", torch.ones(2))  # (lower, upper)
        self.register_buffer("energy_ready", torch.zeros((), dtype=torch.bool))
        self.last_gate: Tensor | None = None  # [B, M] of the last predicted chunk

    # -- batch contract
    def frozen_encoders(self) -> tuple[tuple[str, str], ...]:
        return () if self.config.vision == "conv" else (("semantic", self.config.encoder_preset),)

    def input_keys(self) -> list[str]:
        out = super().input_keys()
        return out + [keys.TASK] if self.config.text_encoder is not None else out

    # -- energy statistics (Eq. 17)
    def energy_stats(self) -> EnergyStats:
        return EnergyStats(self.energy_mu_upper, self.energy_mu_lower, self.energy_sigma[1], self.energy_sigma[0],
                           self.config.energy_upper_center == "chunk_start")

    @torch.no_grad()
    def fit_energy_stats(self, chunks: Tensor, valid: Tensor | None = None, rest: Tensor | None = None
                         ) -> EnergyStats:
        """Set Eq. 17's centres and scales from action chunks ``[N, H, A]`` (or frames
        ``[N, A]``) in model space; ``valid [N, H]``; ``rest [A]``: the standing action in
        model space (the zero command, normalized like the data; default zeros)."""
        a = chunks.to(self.energy_mu_upper.device, torch.float32)
        if a.ndim == 2:
            a = a.unsqueeze(1)
        if a.ndim != 3 or a.shape[-1] != self.config.action_dim or a.shape[0] == 0:
            raise ValueError(f"rise: energy statistics need action chunks [N, H, {self.config.action_dim}], "
                             f"got {tuple(chunks.shape)}")
        st = fit_energy_stats(a, valid, self.upper, self.lower, upper_center=self.config.energy_upper_center,
                              lower_center=self.config.energy_lower_center, rest=rest)
        self.energy_mu_upper.copy_(st.mu_upper)
        self.energy_mu_lower.copy_(st.mu_lower)
        self.energy_sigma.copy_(torch.stack([torch.as_tensor(st.sigma_lower), torch.as_tensor(st.sigma_upper)]))
        self.energy_ready.fill_(True)
        return self.energy_stats()

    def prepare(self, data: Any, *, normalizer: Any = None) -> EnergyStats:
        """Fit the energy statistics on ``data``'s action chunks, normalized by ``normalizer``
        as training batches are: a :class:`~wamlab.data.windows.WindowDataset` (every
        frame's chunk of ``chunk_size`` actions, cut at the episode end), a dataset of
        samples with ``action [H, A]`` (and ``action_is_pad``), or a tensor."""
        h = self.config.chunk_size
        valid = None
        if isinstance(data, Tensor):
            chunks = data
        elif hasattr(data, "dataset") and hasattr(data, "episodes") and hasattr(data.dataset, "episode"):
            key = getattr(data, "action_key", None) or keys.ACTION
            parts, masks = [], []
            for e in data.episodes:
                a = torch.as_tensor(data.dataset.episode(int(e), [key])[key], dtype=torch.float32)
                idx = torch.arange(len(a)).unsqueeze(1) + torch.arange(h)
                masks.append(idx < len(a))
                parts.append(a[idx.clamp(max=len(a) - 1)])
            chunks, valid = torch.cat(parts), torch.cat(masks)
        else:
            samples = [data[i] for i in range(len(data))]
            chunks = torch.stack([torch.as_tensor(s[keys.ACTION], dtype=torch.float32) for s in samples])
            pk = keys.pad_key(keys.ACTION)
            if all(pk in s for s in samples):
                valid = ~torch.stack([torch.as_tensor(s[pk], dtype=torch.bool) for s in samples])
        rest = None
        if normalizer is not None:
            shape = chunks.shape
            chunks = normalizer.normalize({keys.ACTION: chunks.reshape(-1, shape[-1])})[keys.ACTION].reshape(shape)
            rest = normalizer.normalize({keys.ACTION: torch.zeros(1, self.config.action_dim)})[keys.ACTION][0]
        return self.fit_energy_stats(chunks, valid, rest)

    # -- the model
    def encode(self, obs: Mapping[str, Any]) -> tuple[dict[str, Tensor | None], Tensor]:
        """``(expert kwargs, gate logits [B, M])`` for an observation (Eq. 8-10)."""
        b = batch_size(obs, self.config)
        z, valid = self.backbone(obs, b)
        ctx: dict[str, Tensor | None] = {"context": z, "context_mask": valid}
        if self.state_proj is not None:
            w = self.state_proj.weight
            state = current_frame(obs[keys.OBS_STATE], 1).to(device=w.device, dtype=w.dtype)
            if state.shape[-1] != self.config.state_dim:
                raise ValueError(f"rise: {keys.OBS_STATE} has size {state.shape[-1]}, "
                                 f"config.state_dim is {self.config.state_dim}")
            ctx["prefix"] = self.state_proj(state).unsqueeze(1)
        return ctx, self.meta(z, valid)

    def expert_velocities(self, x: Tensor, tau: Tensor, ctx: Mapping[str, Tensor | None]) -> Tensor:
        """``[M, B, H, A]``: each expert's velocity (wamlab convention, Eq. 9)."""
        return torch.stack([e(x, tau, **ctx) for e in self.experts])

    def mixed_velocity(self, x: Tensor, tau: Tensor, ctx: Mapping[str, Tensor | None], gate: Tensor) -> Tensor:
        """Eq. 11: ``sum_i g^(i) v^(i)`` -> ``[B, H, A]``."""
        return torch.einsum("bm,mbha->bha", gate.to(x.dtype), self.expert_velocities(x, tau, ctx))

    @torch.no_grad()
    def gate(self, obs: Mapping[str, Any]) -> Tensor:
        """The meta-controller's gate ``g_t [B, M]`` (backbone + meta-controller only)."""
        self.check_batch(obs, training=False)
        return torch.softmax(self.encode(obs)[1].float(), dim=-1)

    def warm(self) -> bool:
        """Whether the next training step uses the warm-up objective (Eq. 21)."""
        mode = self.config.training_mode
        return mode == "energy_only" or (mode == "rise" and int(self.train_step) < self.config.warmup_steps)

    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        c = self.config
        target, pad = action_target(batch, c, self.device, self.name)
        valid = None if pad is None else ~pad
        x0 = fill_padded_actions(target, pad)
        ctx, logits = self.encode(batch)
        log_gate = torch.log_softmax(logits.float(), dim=-1)
        losses = 0.0
        mix = 0.0
        for _ in range(c.n_noise):  # Eq. 13: Monte-Carlo estimate of E_{tau, eps}
            x_tau, tau, _, u = self.flow.noisy(x0)
            preds = self.expert_velocities(x_tau, tau, ctx)
            losses = losses + per_expert_losses(preds, u, valid) / c.n_noise
            with torch.no_grad():
                v_mix = torch.einsum("bm,mbha->bha", log_gate.exp().to(preds.dtype), preds)
                mix = mix + float(flow_loss(v_mix, u, valid)) / c.n_noise
        warm = self.warm()
        pseudo = None
        if warm:
            if not bool(self.energy_ready):
                raise RuntimeError("rise: the energy statistics of Eq. 17 are not fitted; call "
                                   "policy.prepare(dataset, normalizer=...) before training "
                                   "(wamlab.train.train does)")
            pseudo = energy_pseudo_responsibility(x0, valid, self.energy_stats(), c.alpha, self.upper, self.lower)
        loss, parts = rise_objective(losses, log_gate, beta=c.beta, warm=warm, pseudo=pseudo,
                                     lambda_exp=c.lambda_exp, lambda_meta=c.lambda_meta,
                                     lambda_align=c.lambda_align, align_eps=c.align_eps)
        if self.training:
            self.train_step += 1
        gate = log_gate.detach().exp()
        resp = parts["resp"]
        metrics = {"loss": float(loss.detach()), "flow": mix, "loss_exp": float(parts["exp"].detach()),
                   "loss_meta": float(parts["meta"].detach()), "warm": float(warm)}
        if "align" in parts:
            metrics["loss_align"] = float(parts["align"].detach())
        for i in range(c.n_experts):
            metrics[f"expert_{i}"] = float(losses[:, i].detach().mean())
            metrics[f"gate_{i}"] = float(gate[:, i].mean())
            metrics[f"resp_{i}"] = float(resp[:, i].mean())
        if pseudo is not None:
            metrics["pseudo_1"] = float(pseudo[:, 1].mean())
        if c.n_experts > 1:
            metrics["gate_agree"] = float((gate.argmax(-1) == resp.argmax(-1)).float().mean())
        return loss, metrics

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], *, noise: Tensor | None = None,
                             generator: torch.Generator | None = None) -> Tensor:
        """K Euler steps of the gated mixture (Eq. 11-12); the gate is kept in ``last_gate``."""
        self.check_batch(obs, training=False)
        ctx, logits = self.encode(obs)
        gate = torch.softmax(logits.float(), dim=-1)
        self.last_gate = gate.detach()
        shape = (batch_size(obs, self.config), self.config.chunk_size, self.config.action_dim)
        return self.flow.sample(lambda x, t: self.mixed_velocity(x, t, ctx, gate), shape, device=self.device,
                                dtype=torch.float32, generator=generator, noise=noise)

    def pi0_velocities(self, obs_ctx: Mapping[str, Tensor | None]):
        """The experts as RISE writes them: ``(u, tau') -> [M, B, H, A]`` velocities ``u - eps``."""
        return lambda u, tau_pi0: to_pi0_velocity(self.expert_velocities(u, from_pi0_time(tau_pi0), obs_ctx))
