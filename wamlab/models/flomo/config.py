"""Config of FLOMO (:mod:`wamlab.models.flomo.model`), its variants and presets.

FLOMO (../shared/papers/flomo_scene-flow-wam.md) flow-matches 3D scene-flow latents and
action tokens with one shared transformer, given the current observation (frozen-VAE
latents, a clean prefix) and the instruction (cross-attention). Which targets are
predicted is a config choice (§3.4 "any subset of output modalities"; §4.1 ablations):

=========================  ================================  =========================
``variant``                targets (denoised tokens)         paper name
=========================  ================================  =========================
``"flomo"``                scene flow + action               FLOMO (ours)
``"flomo_video"``          scene flow + future video + action FLOMO w/ Video
``"joint_video_action"``   future video + action             Joint Video-Action
``"action_only"``          action                            BC (same trunk, no future)
=========================  ================================  =========================

The paper's BC is "our backbone architecture ... trained from scratch on robot data only"
(§4.1): here ``"action_only"`` trained on the robot windows without the human ones.

``id_probe`` (§4.4, Fig. 4) repurposes the same network as an inverse-dynamics probe:
the *ground-truth* future (``"flow"`` or ``"video"`` latents) enters clean, like the
observation prefix, and only the action tokens are denoised and supervised.

Loss weights (Eq. 4, App. A.4): ``lambda_flow = 1``, ``lambda_action = 0.1`` in
mid-training (raise it to 1.0 for fine-tuning, App. A.2 Table 2), ``lambda_video = 1``
when video is a target (the paper's default ``lambda_v = 0`` means "no video target",
which here is the ``"flomo"`` variant). Per-sample masks (``mask.flow``, ``mask.video``,
``mask.action``) zero a term for samples without that label (human video: no action).

Inference (App. A.3): ``num_inference_steps = 10`` Euler steps on a grid shifted by
``shift = 5`` (the paper uses UniPC; wamlab's one sampler is Euler), the whole chunk of
``chunk_size = 16`` actions executed before re-planning (``n_action_steps = 16``).

Presets:
    ``"test"``:  tiny (width 32, 2 layers), for unit tests.
    ``"cpu"``:   the head camera only, width 64, 4 layers, 4 heads, three latent flow
                 frames (window offsets 5, 10, 15: the offsets the frozen reconstruction
                 encoder saw flow at), 2x2 latent patches (16 tokens per frame).
    ``"paper"``: App. A.1: width 3072, 30 layers, 24 heads (head dim 128), feed-forward
                 14336, a (1, 2, 2) patchifier over a 16x16 latent grid of 16 channels
                 (256 px, stride 16), three views in the prefix, five latent frames for
                 a T = 16 window, 16 actions, N = 10 with shift 5, umT5 stand-in MiniLM.
                 (The 5B backbone and LoRA r=64 are not modelled: the trunk trains fully.)
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab import keys
from wamlab.policy import FLOW_HEAD_REMEDY, PolicyConfig

__all__ = [
    "FUTURE_FLOW_LATENT",
    "FUTURE_VIDEO_LATENT",
    "MASK_FLOW",
    "VARIANTS",
    "FlomoConfig",
    "obs_latent_key",
]

VARIANTS: dict[str, tuple[str, ...]] = {
    "flomo": ("flow",),
    "flomo_video": ("flow", "video"),
    "joint_video_action": ("video",),
    "action_only": (),
}
"""variant -> its future targets besides the action chunk (the sequence order)."""

# Batch keys of precomputed latents (frozen-encoder outputs; see tokenize.py). They
# belong in wamlab.keys once a second model uses them.
FUTURE_FLOW_LATENT = keys.future_key("latent.scene_flow")  # [B, F, C, h, w]
FUTURE_VIDEO_LATENT = keys.future_key("latent.video")  # [B, F, C, h, w]
MASK_FLOW = keys.MASK_PREFIX + "flow"  # per-sample: the sample has a scene-flow target


def obs_latent_key(camera: str) -> str:
    """``observation.latent.<camera>``: the frozen-encoder latent ``[B, C, h, w]`` of a view."""
    keys.image_key(camera)  # validates the name
    return f"{keys.OBS_PREFIX}latent.{camera}"


@dataclasses.dataclass
class FlomoConfig(PolicyConfig):
    """FLOMO config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        variant: ``"flomo"``, ``"flomo_video"`` or ``"joint_video_action"`` (table above).
        id_probe: None, or ``"flow"`` / ``"video"``: inverse-dynamics probe conditioned
            on that ground-truth future (clean tokens), actions the only target.
        id_use_observation: keep the observation prefix in the probe.
        dim, n_layers, n_heads, ffn_ratio: the shared transformer.
        latent_channels, latent_size: the frozen reconstruction encoder's latent grid.
        patch: side of the square latent patch that makes one token (paper (1, 2, 2)).
        flow_window: T of a scene-flow window (§3.2: 16).
        flow_frames: window offsets whose cumulative flow / future RGB is a latent
            frame target (stands in for the VAE's temporal stride 4).
        encoder_preset: preset of ``get_encoder("reconstruction")``.
        text_encoder: None (no instruction), ``"minilm"``, ``"hashing"`` or ``"auto"``.
        lambda_flow, lambda_action, lambda_video: Eq. 4 weights.
        time_schedule: training time sampler (§3.5: ``t ~ U[0, 1]``).
        num_inference_steps, shift: the sampler (App. A.3).
        human_single_view: human samples see only the first camera (App. A.1).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "test": {
            "chunk_size": 16, "n_action_steps": 16, "action_dim": 17, "state_dim": 0,
            "cameras": ("head",), "dim": 32, "n_layers": 2, "n_heads": 2, "ffn_ratio": 2.0,
            "latent_channels": 4, "latent_size": 8, "patch": 2, "flow_frames": (5, 15),
            "encoder_preset": "test", "text_encoder": None,
        },
        "cpu": {
            "noise_scale": FLOW_HEAD_REMEDY["noise_scale"],  # the remedy (wamlab.policy); no state to drop
            "chunk_size": 16, "n_action_steps": 16, "action_dim": 17, "state_dim": 0,
            "cameras": ("head",), "dim": 64, "n_layers": 4, "n_heads": 4, "ffn_ratio": 4.0,
            "latent_channels": 16, "latent_size": 8, "patch": 2, "flow_frames": (5, 10, 15),
            "encoder_preset": "cpu", "text_encoder": "auto",
        },
        "paper": {
            "chunk_size": 16, "n_action_steps": 16, "action_dim": 20, "state_dim": 0,
            "cameras": ("head", "wrist_left", "wrist_right"), "dim": 3072, "n_layers": 30,
            "n_heads": 24, "ffn_ratio": 14336 / 3072, "latent_channels": 16, "latent_size": 16,
            "patch": 2, "flow_frames": (0, 4, 8, 12, 15), "encoder_preset": "paper",
            "text_encoder": "minilm",
        },
    }  # fmt: skip

    name: str = "flomo"
    chunk_size: int = 16
    n_action_steps: int = 16
    action_dim: int = 17
    state_dim: int = 0
    variant: str = "flomo"
    id_probe: str | None = None
    id_use_observation: bool = True
    dim: int = 64
    n_layers: int = 4
    n_heads: int = 4
    ffn_ratio: float = 4.0
    latent_channels: int = 16
    latent_size: int = 8
    patch: int = 2
    flow_window: int = 16
    flow_frames: tuple[int, ...] = (5, 10, 15)
    encoder_preset: str = "cpu"
    text_encoder: str | None = "auto"
    lambda_flow: float = 1.0
    lambda_action: float = 0.1
    lambda_video: float = 1.0
    time_schedule: str = "uniform"
    num_inference_steps: int = 10
    shift: float = 5.0
    human_single_view: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_choice("variant", tuple(VARIANTS))
        self._check_choice("id_probe", (None, "flow", "video"))
        for f in ("dim", "n_layers", "n_heads", "latent_channels", "latent_size", "patch",
                  "flow_window", "num_inference_steps"):
            self._check_int(f, minimum=1)
        if self.dim % self.n_heads:
            raise ValueError(f"{self._where('dim')} ({self.dim}) must be divisible by n_heads ({self.n_heads})")
        if self.dim % 2:
            raise ValueError(f"{self._where('dim')} must be even (2-D sin-cos positions), got {self.dim}")
        if self.latent_size % self.patch:
            raise ValueError(f"{self._where('patch')} ({self.patch}) must divide latent_size ({self.latent_size})")
        if not self.flow_frames or any(
                isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < self.flow_window
                for t in self.flow_frames):
            raise ValueError(f"{self._where('flow_frames')} must be non-empty offsets in "
                             f"[0, {self.flow_window}), got {self.flow_frames!r}")
        if len(set(self.flow_frames)) != len(self.flow_frames) or list(self.flow_frames) != sorted(self.flow_frames):
            raise ValueError(f"{self._where('flow_frames')} must be increasing, got {self.flow_frames!r}")
        self._check_float("ffn_ratio", minimum=1e-3)
        for f in ("lambda_flow", "lambda_action", "lambda_video"):
            self._check_float(f, minimum=0.0)
        self._check_float("shift", minimum=1e-6)
        self._check_choice("time_schedule", ("uniform", "beta"))
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        for f in ("id_use_observation", "human_single_view"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{self._where(f)} must be a bool, got {getattr(self, f)!r}")
        if not self.cameras:
            raise ValueError(f"{self._where('cameras')} must name at least one view (the prefix)")
        if self.state_dim != 0:
            raise ValueError(f"{self._where('state_dim')} must be 0: FLOMO conditions on images and "
                             f"text only (§3.4), got {self.state_dim}")

    # -- derived
    @property
    def targets(self) -> tuple[str, ...]:
        """Future modalities that are denoised (empty for an ID probe)."""
        return () if self.id_probe is not None else VARIANTS[self.variant]

    @property
    def conditions(self) -> tuple[str, ...]:
        """Ground-truth future modalities that enter clean (the ID probe's)."""
        return () if self.id_probe is None else (self.id_probe,)

    @property
    def tokens_per_frame(self) -> int:
        return (self.latent_size // self.patch) ** 2

    @property
    def patch_dim(self) -> int:
        return self.latent_channels * self.patch * self.patch
