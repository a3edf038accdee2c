"""Config of Being-M0.7 (:mod:`wamlab.models.being.model`), with its presets.

Presets:
    ``"paper"``: Table 2 / Table 3 / App. A.4-A.5 of the paper. Prior: 30 MoT layers,
        width 768, 24 heads, visual FFN ratio 6, motion FFN ratio 2. Action expert: 6
        layers, width 384, 8 heads, FFN ratio 4, connected to prior layers
        1, 7, 13, 18, 24, 30 (one-based). Sequence T = 25 frames with K = 5 context
        frames at 5 Hz (``context=5, future=20``), actions at 50 Hz (``decimation=10``
        control steps per prior frame), action chunk H_a = 20 (0.4 s, App. A.4; Table 2
        lists 10, App. A.4 and A.5 both say 20, we follow A.4/A.5), the expert queried
        every chunk (``n_action_steps=20``), the prior refreshed every 3.5 s
        (``refresh_every=175`` control steps), N = 10 flow steps, 224 px frames through a
        DINO ViT-S (``latent_dim=384``; the ``semantic`` encoder's paper preset or real
        DINOv2 weights). The paper does not say how many DINO tokens per frame enter the
        prior; we pool the patch grid to 4 x 4 (+ CLS = 17 tokens per frame).
    ``"cpu"``: the same structure, small enough to pretrain and post-train in the
        notebook's budget on two CPU cores: prior 4 x 64 (4 heads), expert 2 x 64
        (4 heads) connected to prior layers 1 and 4, T = 9 (K = 3 + 6 future) at 5 Hz
        over the 20 Hz sim (``decimation=4``), chunk 16 queried every 8 steps (0.4 s as
        in the paper), prior refreshed every 24 steps (1.2 s, 3 expert queries per
        refresh; the paper reuses one prior rollout for ~9), CLS + 2 x 2 pooled patch
        tokens of the cpu semantic encoder (96-d) per prior frame, and its whole 8 x 8
        grid (+ CLS) for the expert's current frame (``query_pool``).
    ``"test"``: tiny, for unit tests.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import FLOW_HEAD_REMEDY, PolicyConfig

__all__ = ["BeingConfig", "uniform_layers"]

STAGES = ("pretrain", "posttrain")


def uniform_layers(prior_layers: int, expert_layers: int) -> tuple[int, ...]:
    """One-based prior layers spread about uniformly over the prior's depth (App. A.4).

    ``round(1 + j * (L - 1) / (E - 1))`` for ``j = 0 .. E - 1`` (first and last layer
    always included); for L = 30, E = 6 this gives 1, 7, 13, 18, 24, 30, the paper's
    Table 2 choice.
    """
    if expert_layers < 1 or prior_layers < 1:
        raise ValueError(f"layer counts must be >= 1, got prior {prior_layers}, expert {expert_layers}")
    if expert_layers == 1:
        return (prior_layers,)
    step = (prior_layers - 1) / (expert_layers - 1)
    return tuple(int(1 + j * step + 0.5 - 1e-9) for j in range(expert_layers))


@dataclasses.dataclass
class BeingConfig(PolicyConfig):
    """Being-M0.7 config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        stage: ``"pretrain"`` (prior only, L_V + L_M + L_geom on mixed-modality
            samples, §3.4) or ``"posttrain"`` (prior + action expert, L_V + L_M +
            lambda_a L_A, optionally + L_geom).
        context, future: K clean context frames and T - K noisy future frames of the prior.
        decimation: control steps per prior frame (the prior's frame rate is the control
            rate / decimation).
        image_size: frames are rendered at this size (the encoder resizes).
        encoder, encoder_preset: the frozen visual tokenizer
            (``wamlab.encoders.registry.get_encoder``).
        latent_dim: width of the encoder's tokens (cpu semantic: 96).
        visual_pool: the patch grid is average-pooled to ``visual_pool**2`` tokens; with
            the CLS token a frame has ``P = 1 + visual_pool**2`` visual tokens.
        query_pool: the grid of the expert's current-frame latent in ``O_q`` (CLS +
            ``query_pool**2`` pooled patch tokens); ``None``: the prior's ``visual_pool``.
            The paper says neither; the cpu preset keeps the encoder's whole 8 x 8 grid
            there (see the model's deviations).
        motion_dim: 22 (the unified head-root motion of ``wamlab.sim.motion``).
        prior_dim, prior_layers, prior_heads: the MoT prior.
        video_ffn_ratio, motion_ffn_ratio: per-modality FFN expansion (Table 2: 6 and 2).
        text_encoder: instruction features for the cross-attention (``None``, ``"auto"``,
            ``"minilm"``, ``"hashing"``); the paper uses DistilBERT.
        expert_dim, expert_layers, expert_heads, expert_ffn_ratio: the action expert.
        connected_layers: one-based prior layer ``l_j`` feeding expert layer ``j`` (the
            hidden states *before* that layer, §3.3); ``None`` = :func:`uniform_layers`.
        num_inference_steps: N shared Euler steps of prior and expert (App. A.5: 10).
        lambda_traj, lambda_local_vel: weights of L_traj and L_local-vel (the paper does
            not give them).
        lambda_action: lambda_a of the post-training objective.
        geom_in_posttrain: also apply L_geom during post-training.
        freeze_prior: post-train the expert only (the prior gets no gradient).
        refresh_every: control steps between prior refreshes (paper: 3.5 s).
        progress_horizon: control steps that map to execution progress 1.0.
        motion_feedback: feed the robot's observed unified motion (and its deviation
            from the cached plan) to the expert (§3.4 "motion-level feedback path").
        use_cache: at inference reuse the prior's per-step caches between refreshes
            (False: recompute the prior at every expert query).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "test": {
            "chunk_size": 8, "n_action_steps": 3, "action_dim": 16, "state_dim": 35,
            "context": 2, "future": 3, "decimation": 2, "latent_dim": 96, "visual_pool": 1,
            "prior_dim": 32, "prior_layers": 3, "prior_heads": 2,
            "expert_dim": 32, "expert_layers": 2, "expert_heads": 2,
            "num_inference_steps": 4, "refresh_every": 6, "text_encoder": "hashing",
        },
        "cpu": {
            **FLOW_HEAD_REMEDY,  # the proprioception remedy (wamlab.policy)
            "chunk_size": 16, "n_action_steps": 8, "action_dim": 16, "state_dim": 35,
            "context": 3, "future": 6, "decimation": 4, "latent_dim": 96, "visual_pool": 2,
            "query_pool": 8,
            "prior_dim": 64, "prior_layers": 4, "prior_heads": 4,
            "expert_dim": 64, "expert_layers": 2, "expert_heads": 4,
            "num_inference_steps": 10, "refresh_every": 24, "text_encoder": "auto",
        },
        "paper": {
            "chunk_size": 20, "n_action_steps": 20, "action_dim": 16, "state_dim": 35,
            "context": 5, "future": 20, "decimation": 10, "image_size": 224,
            "encoder_preset": "paper", "latent_dim": 384, "visual_pool": 4,
            "prior_dim": 768, "prior_layers": 30, "prior_heads": 24,
            "video_ffn_ratio": 6.0, "motion_ffn_ratio": 2.0,
            "expert_dim": 384, "expert_layers": 6, "expert_heads": 8, "expert_ffn_ratio": 4.0,
            "connected_layers": (1, 7, 13, 18, 24, 30),
            "num_inference_steps": 10, "refresh_every": 175, "progress_horizon": 3000,
            "text_encoder": "minilm",
        },
    }

    name: str = "being"
    chunk_size: int = 16
    n_action_steps: int = 8
    action_dim: int = 16
    state_dim: int = 35
    stage: str = "posttrain"
    context: int = 3
    future: int = 6
    decimation: int = 4
    image_size: int = 64
    encoder: str = "semantic"
    encoder_preset: str = "cpu"
    latent_dim: int = 96
    visual_pool: int = 2
    query_pool: int | None = None
    motion_dim: int = 22
    prior_dim: int = 64
    prior_layers: int = 4
    prior_heads: int = 4
    video_ffn_ratio: float = 6.0
    motion_ffn_ratio: float = 2.0
    text_encoder: str | None = "auto"
    expert_dim: int = 64
    expert_layers: int = 2
    expert_heads: int = 4
    expert_ffn_ratio: float = 4.0
    connected_layers: tuple[int, ...] | None = None
    num_inference_steps: int = 10
    lambda_traj: float = 1.0
    lambda_local_vel: float = 10.0
    lambda_action: float = 1.0
    geom_in_posttrain: bool = True
    freeze_prior: bool = False
    refresh_every: int = 24
    progress_horizon: int = 300
    motion_feedback: bool = True
    use_cache: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_choice("stage", STAGES)
        for f in ("context", "future", "decimation", "image_size", "latent_dim", "visual_pool",
                  "motion_dim", "prior_dim", "prior_layers", "prior_heads", "expert_dim",
                  "expert_layers", "expert_heads", "num_inference_steps", "refresh_every",
                  "progress_horizon"):
            self._check_int(f, minimum=1)
        if self.query_pool is not None:
            self._check_int("query_pool", minimum=1)
        if self.motion_dim != 22:
            raise ValueError(f"{self._where('motion_dim')} must be 22 (wamlab.sim.motion), got {self.motion_dim}")
        for dim_f, heads_f in (("prior_dim", "prior_heads"), ("expert_dim", "expert_heads")):
            if getattr(self, dim_f) % getattr(self, heads_f) != 0:
                raise ValueError(f"{self._where(dim_f)} ({getattr(self, dim_f)}) must be divisible by "
                                 f"{heads_f} ({getattr(self, heads_f)})")
        for f in ("video_ffn_ratio", "motion_ffn_ratio", "expert_ffn_ratio"):
            self._check_float(f, minimum=0.01)
        for f in ("lambda_traj", "lambda_local_vel", "lambda_action"):
            self._check_float(f, minimum=0.0)
        self._check_choice("text_encoder", (None, "auto", "minilm", "hashing"))
        for f in ("geom_in_posttrain", "freeze_prior", "motion_feedback", "use_cache"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{self._where(f)} must be a bool, got {getattr(self, f)!r}")
        if tuple(self.cameras) != ("head",):
            raise ValueError(f"{self._where('cameras')} must be ('head',): the prior sees the egocentric "
                             f"head camera only, got {self.cameras!r}")
        if self.state_dim < 1:
            raise ValueError(f"{self._where('state_dim')} must be >= 1 (proprioception is part of O_q)")
        if self.connected_layers is not None:
            layers = tuple(self.connected_layers)
            if len(layers) != self.expert_layers:
                raise ValueError(f"{self._where('connected_layers')} needs one prior layer per expert layer "
                                 f"({self.expert_layers}), got {layers}")
            for l in layers:
                if isinstance(l, bool) or not isinstance(l, int) or not 1 <= l <= self.prior_layers:
                    raise ValueError(f"{self._where('connected_layers')} entries must be one-based prior "
                                     f"layers in [1, {self.prior_layers}], got {layers}")
        if self.refresh_every > self.future * self.decimation:
            raise ValueError(f"{self._where('refresh_every')} ({self.refresh_every}) must be <= future * "
                             f"decimation ({self.future * self.decimation}): the cached plan must cover "
                             f"the control steps until the next refresh")
        if self.refresh_every < self.n_action_steps:
            raise ValueError(f"{self._where('refresh_every')} ({self.refresh_every}) must be >= "
                             f"n_action_steps ({self.n_action_steps}): the prior is refreshed at a lower "
                             f"rate than the expert is queried")

    # -- derived
    @property
    def window(self) -> int:
        """T = K + future frames of the prior's window."""
        return self.context + self.future

    @property
    def tokens_per_frame(self) -> int:
        """P: CLS + pooled patch tokens per frame."""
        return 1 + self.visual_pool ** 2

    @property
    def query_grid(self) -> int:
        """The pooled patch grid of the expert's current-frame latent."""
        return self.visual_pool if self.query_pool is None else self.query_pool

    @property
    def query_tokens(self) -> int:
        """CLS + pooled patch tokens of the expert's current-frame latent."""
        return 1 + self.query_grid ** 2

    @property
    def layers_connected(self) -> tuple[int, ...]:
        """One-based prior layers connected to the expert layers."""
        if self.connected_layers is not None:
            return tuple(self.connected_layers)
        return uniform_layers(self.prior_layers, self.expert_layers)
