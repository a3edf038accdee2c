"""LaST 1.0: encoder-free unified latent world-action model, registered as ``"last"``.

Paper: ../shared/papers/last1.0_control-centric-latent-wam.md. Read top to bottom:

1. **Encoder-free multimodal projection** (§III-B.1, Fig. 2a). Raw pixels of every view
   go through a two-layer conv patch embedder (:class:`PatchEmbedder`: conv ``p/2``
   stride ``p/2``, GELU, conv 2 stride 2 -> ``dim``), no vision encoder. The instruction
   is tokenised into words hashed to ids of a learned embedding table
   (:class:`HashTokenizer`; the paper uses the Qwen3 tokenizer + LLM embeddings). A
   flow-matching timestep token (:class:`~wamlab.nn.embed.TimestepEmbedder` of ``u``)
   and, in the cpu preset only, one state token complete the **context** group. The
   noisy future latents and the noisy action chunk are projected by their own linear
   layers into the **latent** and **action** groups: ``[X_context, X_latent, X_action]``.
2. **Backbone** (§III-B.2, Fig. 2b): ``n_layers`` pre-norm decoder blocks
   (:class:`LaSTBlock`): LaST-Attention, then a task-routed MoE FFN
   (:class:`~wamlab.nn.moe.TaskRoutedMoE`: context / latent / action experts,
   deterministic routing by token group; ``ffn="dense"``: one FFN with 3x the hidden
   width, the parameter-matched dense ablation of Fig. 3f).
3. **LaST-Attention with 4D-RoPE** (§III-C, Eq. 1): every token has a coordinate tuple
   ``p = (n, y, x, tau)`` (:func:`token_layout`): language and the state/time tokens use
   only the sequence axis; the patches of one image share a sequence index and tau = 0
   and span (y, x); latent token (arm a, frame f, slot r) has ``n = n_lat + a R' + r``
   and ``tau = delta_f``; action step h has the one sequence index ``n_act`` and
   ``tau = h + 1`` (the chunk ``a_{t..t+H-1}`` is the paper's ``a_{t+1:t+H}``), so a
   latent frame and the action that leads to it share tau. Queries and keys of each head
   are split into per-axis subspaces rotated with bases 1e6 / 1e4 / 1e4 / 1e2
   (:func:`wamlab.nn.rope.last_4d_rope`). Ablations (Fig. 3e) fold a removed axis into
   the sequence index so that no two slots collide (``rope`` = 3d / 2d / 1d).
4. **Heads** (§III-B.3): branch-specific final LayerNorms and 2-layer MLPs give
   ``V_A = G_A(H_A)`` and ``V_Z = G_Z(H_Z)``.
5. **Branch-decoupled mask** (§III-D.3): context attends context; latent attends context
   and latent; action attends context and action -- never latent
   (:func:`~wamlab.nn.attention.branch_decoupled_mask`). ``mask="coupled"`` lets latent
   and action tokens attend each other (Fig. 3c).
6. **Training** (§III-E, Eq. 2): ``u ~ Beta(1.5, 1)`` (wamlab's convention, 0 = data), one
   ``u`` per sample shared by both branches, ``Y_u = (1 - u) Y + u eps``, ``V_Y = eps - Y``,
   ``L = L_A + lambda_lat L_Z`` (masked MSE, :func:`~wamlab.nn.flow.flow_loss`; padded
   chunk steps and future frames past the episode end are not supervised). The targets
   ``future.latent`` are precomputed offline and z-normalised (:mod:`.targets`).
7. **Inference** (§III-E): with the decoupled mask the latent tokens are not built at
   all (``keep_latent=False``): Euler with K = 4 steps from ``N(0, I)`` at u = 1 on the
   action branch alone. ``keep_latent=True`` (and the coupled mask, which needs it)
   integrates latent and action jointly -- what the probes read and the bench compares.

Normalisation lives outside the model (state / action quantiles: ``wamlab.data.Normalizer``).

Deviation of the "cpu" preset (the proprioception remedy, ``wamlab.policy.FLOW_HEAD_REMEDY``):
LaST 1.0 feeds the proprioceptive state to the action branch and samples from noise; the cpu preset drops the state for half of the training samples
(``state_dropout``) and integrates the action ODE from the prior's mean (``noise_scale
= 0``) at inference, since a small head fed the state copies it and ignores its camera.
The "paper" preset keeps the paper's inputs and sampler.
"""

from __future__ import annotations

import hashlib
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.models.common import (
    action_target,
    batch_size,
    current_frame,
    fill_padded_actions,
    task_list,
)
from wamlab.models.last.config import LaSTConfig
from wamlab.nn.attention import Attention, branch_decoupled_mask, group_mask
from wamlab.nn.embed import TimestepEmbedder
from wamlab.nn.flow import FlowMatching, flow_loss
from wamlab.nn.moe import TaskRoutedMoE
from wamlab.nn.rope import LAST_4D_BASES, MultiAxisRoPE, last_4d_split
from wamlab.nn.transformer import FeedForward
from wamlab.policy import Policy, register_policy

__all__ = [
    "CONTEXT",
    "LATENT",
    "ACTION",
    "FUTURE_LATENT",
    "HashTokenizer",
    "LaSTBlock",
    "LaSTPolicy",
    "PatchEmbedder",
    "TokenLayout",
    "coupled_mask",
    "rope_for",
    "token_layout",
]

log = logging.getLogger(__name__)

CONTEXT, LATENT, ACTION = 0, 1, 2  # token groups = TaskRoutedMoE expert ids (LAST_EXPERTS order)
FUTURE_LATENT = keys.future_key("latent")  # [B, arms * F * R, D] z-normalised targets
_WORD = re.compile(r"[a-z0-9]+")


# ----------------------------------------------------------------------------------
# tokens


class HashTokenizer:
    """Words (lower-cased ``[a-z0-9]+``) -> ids in ``[1, vocab)`` by BLAKE2b; 0 = padding.

    Deterministic across processes. ``__call__(texts) -> (ids [B, L], valid [B, L])``,
    truncated / padded to ``max_len``.
    """

    def __init__(self, vocab_size: int, max_len: int) -> None:
        self.vocab_size, self.max_len = int(vocab_size), int(max_len)
        self._cache: dict[str, list[int]] = {}

    def ids(self, text: str) -> list[int]:
        if text not in self._cache:
            out = []
            for w in _WORD.findall(text.lower())[: self.max_len]:
                h = int.from_bytes(hashlib.blake2b(w.encode(), digest_size=8).digest(), "little")
                out.append(1 + h % (self.vocab_size - 1))
            self._cache[text] = out
        return self._cache[text]

    def __call__(self, texts: Sequence[str]) -> tuple[Tensor, Tensor]:
        ids = torch.zeros(len(texts), self.max_len, dtype=torch.long)
        for i, t in enumerate(texts):
            row = self.ids(t)
            if row:
                ids[i, : len(row)] = torch.tensor(row)
        return ids, ids > 0


class PatchEmbedder(nn.Module):
    """§III-B.1's lightweight projection: images ``[B, 3, S, S]`` -> tokens ``[B, g*g, dim]``.

    Conv(3 -> hidden, k = s = p/2), GELU, Conv(hidden -> dim, k = s = 2): each token sees
    exactly one ``p x p`` patch of raw pixels (row-major tokens, ``g = S / p``).
    """

    def __init__(self, dim: int, patch_size: int, hidden: int, image_size: int) -> None:
        super().__init__()
        self.image_size, self.patch_size = image_size, patch_size
        self.grid = image_size // patch_size
        half = patch_size // 2
        self.conv1 = nn.Conv2d(3, hidden, half, stride=half)
        self.act = nn.GELU()
        self.conv2 = nn.Conv2d(hidden, dim, 2, stride=2)

    def forward(self, images: Tensor) -> Tensor:
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = nn.functional.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                          align_corners=False, antialias=True)
        x = self.conv2(self.act(self.conv1(x * 2.0 - 1.0)))
        return x.flatten(2).transpose(1, 2)


# ----------------------------------------------------------------------------------
# token layout: groups and 4D coordinates


@dataclass(frozen=True)
class TokenLayout:
    """Groups and (n, y, x, tau) coordinates of every token of one sample, in order.

    ``groups [N]`` (CONTEXT / LATENT / ACTION), ``coords [N, 4]`` (int), ``kind`` per
    token (``"text"``, ``"state"``, ``"time"``, ``"image"``, ``"latent"``, ``"action"``),
    and the slices of the three groups.
    """

    groups: Tensor
    coords: Tensor
    kinds: tuple[str, ...]
    n_text: int
    n_context: int
    n_latent: int
    n_action: int

    @property
    def context(self) -> slice:
        return slice(0, self.n_context)

    @property
    def latent(self) -> slice:
        return slice(self.n_context, self.n_context + self.n_latent)

    @property
    def action(self) -> slice:
        return slice(self.n_context + self.n_latent, self.n_context + self.n_latent + self.n_action)


def token_layout(config: LaSTConfig, *, include_latent: bool = True) -> TokenLayout:
    """§III-C.1 coordinate allocation (see the module docstring, item 3).

    Order: text (``max_text_len``), state (optional), time, images (one per camera, g*g
    patches each), latent (arms x F x R'), action (H). Coordinates do not depend on
    ``include_latent``: dropping the latent group leaves every other token where it was.
    """
    c = config
    rows: list[tuple[int, int, int, int, int, str]] = []  # group, n, y, x, tau, kind
    n = 0
    for _ in range(c.max_text_len):
        rows.append((CONTEXT, n, 0, 0, 0, "text"))
        n += 1
    if c.use_state:
        rows.append((CONTEXT, n, 0, 0, 0, "state"))
        n += 1
    rows.append((CONTEXT, n, 0, 0, 0, "time"))
    n += 1
    for _ in c.cameras:
        for y in range(c.grid):
            for x in range(c.grid):
                rows.append((CONTEXT, n, y, x, 0, "image"))
        n += 1
    r_tok = c.latent_tokens_per_frame
    n_lat0 = n
    if c.has_latent:
        for a in range(len(c.latent_arms)):
            for delta in c.future_offsets:
                for r in range(r_tok):
                    rows.append((LATENT, n_lat0 + a * r_tok + r, 0, 0, delta, "latent"))
        n = n_lat0 + len(c.latent_arms) * r_tok
    for h in range(c.chunk_size):
        rows.append((ACTION, n, 0, 0, h + 1, "action"))
    n_ctx = sum(1 for r in rows if r[0] == CONTEXT)
    n_lat = sum(1 for r in rows if r[0] == LATENT)
    if not include_latent:
        rows = [r for r in rows if r[0] != LATENT]
    groups = torch.tensor([r[0] for r in rows], dtype=torch.long)
    coords = torch.tensor([r[1:5] for r in rows], dtype=torch.long)
    return TokenLayout(groups, coords, tuple(r[5] for r in rows), c.max_text_len, n_ctx,
                       n_lat if include_latent else 0, c.chunk_size)


def _flat_index(config: LaSTConfig, layout: TokenLayout, kinds: set[str]) -> Tensor:
    """Sequence coordinates where tokens of ``kinds`` get distinct, increasing indices.

    Used when a RoPE axis is removed: the tokens that axis told apart (image patches for
    y/x, latent and action slots for tau) are laid out one after another instead, in
    token order, and every later index is shifted so that no two slots collide.
    """
    full = token_layout(config, include_latent=True)
    out, n, last_key = [], -1, None
    for kind, (seq, _y, _x, _tau) in zip(full.kinds, full.coords.tolist(), strict=True):
        key = ("u", len(out)) if kind in kinds else ("s", seq)
        if key != last_key:
            n += 1
            last_key = key
        out.append(n)
    flat = torch.tensor(out, dtype=torch.long)
    if layout.n_latent == 0 and full.n_latent > 0:
        keep = full.groups != LATENT
        flat = flat[keep]
    return flat


def rope_positions(config: LaSTConfig, layout: TokenLayout) -> Tensor:
    """Positions ``[N, A]`` for the configured RoPE variant (A = 4, 3, 2 or 1 axes)."""
    n, y, x, tau = layout.coords.unbind(-1)
    r = config.rope
    if r == "4d":
        return layout.coords.clone()
    if r == "3d":  # no time axis: latent / action slots get their own sequence indices
        return torch.stack([_flat_index(config, layout, {"latent", "action"}), y, x], dim=-1)
    if r == "2d":  # no image axes: patches get their own sequence indices
        return torch.stack([_flat_index(config, layout, {"image"}), tau], dim=-1)
    return _flat_index(config, layout, {"image", "latent", "action"})[:, None]  # 1d


def rope_for(config: LaSTConfig) -> MultiAxisRoPE:
    """The MultiAxisRoPE of ``config.rope``: 4d = ``last_4d_rope``; fewer axes share the
    head dim equally (leftover pairs to the sequence axis) with the paper's bases."""
    hd = config.head_dim
    if config.rope == "4d":
        return MultiAxisRoPE(hd, last_4d_split(hd), LAST_4D_BASES)
    bases = {"3d": LAST_4D_BASES[:3], "2d": (LAST_4D_BASES[0], LAST_4D_BASES[3]),
             "1d": LAST_4D_BASES[:1]}[config.rope]
    pairs = hd // 2
    each, extra = divmod(pairs, len(bases))
    dims = [2 * (each + extra)] + [2 * each] * (len(bases) - 1)
    return MultiAxisRoPE(hd, dims, bases)


def coupled_mask(groups: Tensor) -> Tensor:
    """Fig. 3c's "coupled attention": context attends context; latent and action tokens
    attend context, latent and action (so actions read the latents)."""
    allow = torch.tensor([[True, False, False], [True, True, True], [True, True, True]],
                         device=groups.device)
    return group_mask(groups, allow)


# ----------------------------------------------------------------------------------
# backbone


class LaSTBlock(nn.Module):
    """Pre-norm decoder block: LaST-Attention (RoPE + mask), then the routed MoE FFN.

    ``forward(x [B, N, D], groups [N], mask [B|1, N, N], rope (cos, sin)) -> [B, N, D]``.
    """

    def __init__(self, dim: int, n_heads: int, ffn_ratio: float, ffn: str, qk_norm: bool) -> None:
        super().__init__()
        self.norm1 = nn.RMSNorm(dim, eps=1e-6)
        self.attn = Attention(dim, n_heads, qk_norm=qk_norm)
        self.norm2 = nn.RMSNorm(dim, eps=1e-6)
        self.routed = ffn == "moe"
        self.ffn = TaskRoutedMoE(dim, ffn_ratio=ffn_ratio) if self.routed else FeedForward(dim, 3 * ffn_ratio)

    def forward(self, x: Tensor, groups: Tensor, mask: Tensor, rope: tuple[Tensor, Tensor]) -> Tensor:
        x = x + self.attn(self.norm1(x), mask=mask, rope=rope)
        h = self.norm2(x)
        return x + (self.ffn(h, groups) if self.routed else self.ffn(h))


def _head(dim: int, out: int) -> nn.Sequential:
    """Branch-specific final norm + 2-layer MLP (§III-B.3)."""
    return nn.Sequential(nn.LayerNorm(dim, eps=1e-6), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, out))


# ----------------------------------------------------------------------------------
# policy


@register_policy("last")
class LaSTPolicy(Policy):
    """LaST 1.0 policy (see the module docstring)."""

    config_class = LaSTConfig

    @classmethod
    def prepare_data(cls, request: Any) -> Any:
        """``wamlab train``'s prepare hook (``wamlab.prepare``): a collected dataset -> this
        policy, its training and held-out data (:func:`wamlab.models.last.prepare.prepare_data`)."""
        # lazy: the data side (pyarrow) is not needed to build the policy; and a cycle via last.targets
        from wamlab.models.last.prepare import prepare_data

        return prepare_data(request)

    def __init__(self, config: LaSTConfig) -> None:
        super().__init__(config)
        c = config
        d = c.dim
        self.tokenizer = HashTokenizer(c.vocab_size, c.max_text_len)
        self.text_embed = nn.Embedding(c.vocab_size, d)
        self.state_proj = nn.Linear(c.state_dim, d) if c.use_state else None
        self.time_embed = TimestepEmbedder(d)
        self.patch = PatchEmbedder(d, c.patch_size, c.patch_hidden, c.image_size)
        self.latent_in = nn.Linear(c.latent_in_dim, d) if c.has_latent else None
        self.action_in = nn.Linear(c.action_dim, d)
        self.blocks = nn.ModuleList(LaSTBlock(d, c.n_heads, c.ffn_ratio, c.ffn, c.qk_norm)
                                    for _ in range(c.n_layers))
        self.action_head = _head(d, c.action_dim)
        self.latent_head = _head(d, c.latent_in_dim) if c.has_latent else None
        self.rope = rope_for(c)
        self.flow = FlowMatching(schedule="beta", alpha=c.time_alpha, beta=c.time_beta, s=c.time_s,
                                 num_steps=c.num_inference_steps, noise_scale=c.noise_scale)
        self._warned = False
        for include in (True, False):
            lay = token_layout(c, include_latent=include)
            tag = "full" if include else "drop"
            mask = branch_decoupled_mask(lay.groups) if c.mask == "decoupled" else coupled_mask(lay.groups)
            self.register_buffer(f"_groups_{tag}", lay.groups, persistent=False)
            self.register_buffer(f"_mask_{tag}", mask, persistent=False)
            self.register_buffer(f"_pos_{tag}", rope_positions(c, lay), persistent=False)
        self.layout_full = token_layout(c, include_latent=True)
        self.layout_drop = token_layout(c, include_latent=False)

    # -- batch contract
    def input_keys(self) -> list[str]:
        out = [keys.image_key(cam) for cam in self.config.cameras]
        if self.config.use_state:
            out.insert(0, keys.OBS_STATE)
        return out + [keys.TASK]

    # -- context
    def encode_context(self, obs: Mapping[str, Any]) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(prefix [B, L + state, D], images [B, V*g*g, D], text_valid [B, L])``: the
        context tokens that do not depend on the flow time (the time token goes between)."""
        c = self.config
        dev = self.device
        b = batch_size(obs, c)
        texts = task_list(obs[keys.TASK], b)
        if len(texts) != b:
            raise ValueError(f"last: {keys.TASK} has {len(texts)} instructions for a batch of {b}")
        ids, valid = self.tokenizer(texts)
        parts = [self.text_embed(ids.to(dev))]
        if self.state_proj is not None:
            state = current_frame(obs[keys.OBS_STATE], 1).to(device=dev, dtype=torch.float32)
            if state.shape[-1] != c.state_dim:
                raise ValueError(f"last: {keys.OBS_STATE} has size {state.shape[-1]}, config.state_dim is {c.state_dim}")
            parts.append(self.state_proj(state).unsqueeze(1))
        views = [current_frame(obs[keys.image_key(cam)], 3) for cam in c.cameras]
        imgs = torch.stack(views, 1).to(dev)  # [B, V, 3, H, W]
        tok = self.patch(imgs.flatten(0, 1)).unflatten(0, (b, len(c.cameras))).flatten(1, 2)
        return torch.cat(parts, 1), tok, valid.to(dev)

    def _attention_mask(self, full: bool, text_valid: Tensor) -> Tensor:
        """Group mask ``[N, N]`` and text key padding -> ``[B, N, N]`` (True = may attend)."""
        base = self._mask_full if full else self._mask_drop
        b, L = text_valid.shape
        key_ok = torch.ones(b, base.shape[0], dtype=torch.bool, device=base.device)
        key_ok[:, :L] = text_valid
        key_ok[:, :L] |= ~text_valid.any(dim=1, keepdim=True)  # an empty instruction: keep its pads
        return base.unsqueeze(0) & key_ok[:, None, :]

    def backbone(self, ctx: tuple[Tensor, Tensor, Tensor | None], tau: Tensor, actions: Tensor,
                 latents: Tensor | None = None) -> tuple[Tensor, Tensor | None, Tensor]:
        """One velocity evaluation.

        Args:
            ctx: :meth:`encode_context` output.
            tau: flow time ``[B]``.
            actions: noisy chunk ``[B, H, A]``.
            latents: noisy latent tokens ``[B, N_lat, latent_in_dim]`` or None (the latent
                branch dropped; only allowed with the decoupled mask).

        Returns:
            ``(v_action [B, H, A], v_latent [B, N_lat, latent_in_dim] | None, h_action [B, H, D])``.
        """
        c = self.config
        full = latents is not None
        if not full and c.mask == "coupled" and c.has_latent:
            raise ValueError("last: the coupled mask lets actions attend latents; the latent branch "
                             "cannot be dropped (pass latents)")
        if full and not c.has_latent:
            raise ValueError("last: this config has no latent branch (latent_target='none')")
        prefix, images, text_valid = ctx
        parts = [prefix, self.time_embed(tau.reshape(-1).to(prefix.device)).unsqueeze(1), images]
        if full:
            parts.append(self.latent_in(latents))
        parts.append(self.action_in(actions))
        x = torch.cat(parts, 1)
        groups = self._groups_full if full else self._groups_drop
        pos = self._pos_full if full else self._pos_drop
        if x.shape[1] != groups.shape[0]:
            raise RuntimeError(f"last: built {x.shape[1]} tokens, the layout has {groups.shape[0]}")
        rope = self.rope(pos)
        mask = self._attention_mask(full, text_valid)
        for blk in self.blocks:
            x = blk(x, groups, mask, rope)
        lay = self.layout_full if full else self.layout_drop
        h_act = x[:, lay.action]
        v_lat = self.latent_head(x[:, lay.latent]) if full else None
        return self.action_head(h_act), v_lat, h_act

    # -- latent target layout
    def group_latents(self, z: Tensor) -> Tensor:
        """``future.latent [B, arms*F*R, D]`` -> backbone latent tokens ``[B, arms*F*R/g, g*D]``."""
        c = self.config
        want = (len(c.latent_arms) * c.num_future_frames * c.latent_tokens, c.latent_token_dim)
        if z.ndim != 3 or tuple(z.shape[1:]) != want:
            raise ValueError(f"last: {FUTURE_LATENT} must be [B, {want[0]}, {want[1]}] "
                             f"(arms x F x R tokens of width D), got {tuple(z.shape)}")
        return z.reshape(z.shape[0], -1, c.latent_in_dim)

    def ungroup_latents(self, z: Tensor) -> Tensor:
        """Inverse of :meth:`group_latents`: ``[B, arms, F, R, D]``."""
        c = self.config
        return z.reshape(z.shape[0], len(c.latent_arms), c.num_future_frames, c.latent_tokens,
                         c.latent_token_dim)

    def _latent_valid(self, batch: Mapping[str, Any], b: int, dev: torch.device) -> Tensor:
        """``[B, N_lat]`` True where the future frame exists (``future.latent_is_pad`` [B, F])."""
        c = self.config
        pad = batch.get(keys.pad_key(FUTURE_LATENT))
        per_frame = c.latent_tokens_per_frame
        if pad is None:
            return torch.ones(b, c.num_latent_tokens, dtype=torch.bool, device=dev)
        pad = pad.to(device=dev, dtype=torch.bool)
        if tuple(pad.shape) != (b, c.num_future_frames):
            raise ValueError(f"last: {keys.pad_key(FUTURE_LATENT)} must be [B, F={c.num_future_frames}], "
                             f"got {tuple(pad.shape)}")
        valid = (~pad).repeat_interleave(per_frame, dim=1)  # [B, F * R'] for one arm
        return valid.repeat(1, len(c.latent_arms))

    # -- API
    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        self.check_batch(batch, training=True)
        c = self.config
        dev = self.device
        target, pad = action_target(batch, c, dev, self.name)
        ctx = self.encode_context(batch)
        b = target.shape[0]
        clean = {"action": fill_padded_actions(target, pad)}
        z_valid = None
        if c.has_latent:
            if FUTURE_LATENT in batch:
                z0 = self.group_latents(batch[FUTURE_LATENT].to(device=dev, dtype=torch.float32))
                # frames past the episode end carry no target: zero them so that what a dataset
                # repeats there reaches neither the loss (masked below) nor the network input
                z_valid = self._latent_valid(batch, b, dev)
                clean["latent"] = torch.where(z_valid[..., None], z0, torch.zeros_like(z0))
            elif not self._warned:
                log.warning("last: the batch has no %r; training the action branch only", FUTURE_LATENT)
                self._warned = True
        # Eq. 2: one u per sample shared by both branches
        noisy, tau, _, target_velocity = self.flow.noisy_streams(clean)
        v_a, v_z, _ = self.backbone(ctx, tau, noisy["action"], noisy.get("latent"))
        loss_a = flow_loss(v_a, target_velocity["action"], None if pad is None else ~pad)
        metrics = {"action": float(loss_a.detach())}
        loss = loss_a
        if "latent" in clean:
            loss_z = flow_loss(v_z, target_velocity["latent"], z_valid)
            loss = loss_a + c.lambda_lat * loss_z
            metrics["latent"] = float(loss_z.detach())
        metrics["loss"] = float(loss.detach())
        return loss, metrics

    @torch.no_grad()
    def predict_action_chunk(self, obs: Mapping[str, Any], *, noise: Tensor | None = None,
                             generator: torch.Generator | None = None, keep_latent: bool = False) -> Tensor:
        """Euler with K steps from noise at u = 1 to u = 0 (§III-E).

        With the decoupled mask and ``keep_latent=False`` the latent tokens are never
        built; otherwise latent and action are integrated jointly (:meth:`sample`).
        """
        return self.sample(obs, noise=noise, generator=generator, keep_latent=keep_latent)["action"]

    @torch.no_grad()
    def sample(self, obs: Mapping[str, Any], *, noise: Tensor | None = None,
               latent_noise: Tensor | None = None, generator: torch.Generator | None = None,
               keep_latent: bool = True) -> dict[str, Tensor]:
        """Sample a chunk (and the future latents when kept).

        Returns ``{"action": [B, H, A], "latent": [B, arms, F, R, D] (kept only),
        "action_hidden": [B, H, D]}`` -- the last step's final-layer action states.
        """
        self.check_batch(obs, training=False)
        c = self.config
        dev = self.device
        keep = keep_latent or (c.mask == "coupled" and c.has_latent)
        keep = keep and c.has_latent
        ctx = self.encode_context(obs)
        b = ctx[0].shape[0]
        shapes = {"action": (b, c.chunk_size, c.action_dim)}
        given = {}
        if noise is not None:
            given["action"] = noise.to(dev)
        if keep:
            shapes["latent"] = (b, c.num_latent_tokens, c.latent_in_dim)
            if latent_noise is not None:
                given["latent"] = latent_noise.to(dev)
        action_hidden = []  # the final-layer action states of each step

        def velocity(state: dict[str, Tensor], tau: Tensor, step: int) -> dict[str, Tensor]:
            v_a, v_z, h_act = self.backbone(ctx, tau, state["action"], state.get("latent"))
            action_hidden.append(h_act)
            return {"action": v_a, "latent": v_z} if keep else {"action": v_a}

        sample = self.flow.sample_streams(velocity, shapes, device=dev, generator=generator, noise=given)
        out = {"action": sample["action"], "action_hidden": action_hidden[-1]}
        if keep:
            out["latent"] = self.ungroup_latents(sample["latent"])
        return out
