"""Config of LaST 1.0 (:mod:`wamlab.models.last.model`), with its presets.

Every switch of the paper's ablations (§IV-B, Fig. 3, Table IV) is a field:

* ``latent_target`` -- what the latent branch predicts (Fig. 3a / Table III):
  ``"geometry_registers"`` (VGGT-Omega's registers; here wamlab's frozen geometry
  encoder), ``"geometry_pooled"`` (its full patch features pooled to 16 tokens per
  frame), ``"reconstruction"`` (Wan 2.2 VAE latents; here wamlab's conv autoencoder),
  ``"semantic"`` (DINOv3; here wamlab's DINO-style ViT) or ``"none"`` (no latent branch,
  the paper's lambda_lat = 0 column);
* ``mask`` -- ``"decoupled"`` (§III-D.3: action tokens never attend latent tokens, so
  inference drops the latent branch) or ``"coupled"`` (latent and action tokens attend
  each other; inference must run both), Fig. 3c;
* ``rope`` -- ``"4d"`` (n, y, x, tau), ``"3d"`` (no time axis), ``"2d"`` (no image axes),
  ``"1d"`` (sequence only), Fig. 3e; see ``model.token_layout`` for how a removed axis is
  folded into the sequence index;
* ``ffn`` -- ``"moe"`` (task-routed experts, §III-B.2) or ``"dense"`` (one FFN with the
  parameters of the three experts, Fig. 3f);
* ``lambda_lat`` (Eq. 2, default 0.1) and ``num_future_frames`` F (§III-D.2, default 4;
  offsets ``delta_f = f H / F``), Table IV.

Presets:
    ``"cpu"``: 64 px head + both wrist views cut into 4 x 4 patches of 16 px by the
        two-layer conv embedder (16 tokens per view), width 96, 3 layers, 3 heads
        (head dim 32 -> 4D-RoPE subspaces of 8 channels), H = 8, F = 4, the 16 registers
        of each future wrist frame grouped into ``latent_group`` = 8 consecutive tokens
        per latent token (2 tokens of 8 x 96 numbers per frame and arm: 16 latent tokens
        instead of 128; every number of the target is still predicted). A state token
        is added (the paper's context has none; wamlab's G1 needs its proprioception).
    ``"paper"``: §III-B / IV-A: a 20-layer Qwen3-1.7B-sized backbone (d_h = 2048, 16
        heads of 128, FFN 6144 per expert, QK-norm), 256 px views, the Qwen3 vocabulary
        (151,936) for language tokens, H = 8, F = 4, R = 16 register tokens per frame
        (no grouping), lambda_lat = 0.1, Beta(1.5, 1) time, K = 4 Euler steps, no state
        token. The register width of VGGT-Omega is not stated; 2048 is assumed.
    ``"test"``: tiny, for unit tests.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import FLOW_HEAD_REMEDY, PolicyConfig

__all__ = ["FFNS", "LATENT_TARGETS", "MASKS", "ROPES", "LaSTConfig"]

LATENT_TARGETS = ("geometry_registers", "geometry_pooled", "reconstruction", "semantic", "none")
MASKS = ("decoupled", "coupled")
ROPES = ("4d", "3d", "2d", "1d")
FFNS = ("moe", "dense")


@dataclasses.dataclass
class LaSTConfig(PolicyConfig):
    """LaST 1.0 config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        image_size: side every view is resized to.
        patch_size: total stride of the two-layer conv patch embedder (conv ``p/2`` with
            stride ``p/2``, GELU, conv 2 with stride 2); the grid is ``image_size / p``.
        patch_hidden: channels between the two conv layers.
        dim, n_layers, n_heads, ffn_ratio, qk_norm: the decoder backbone.
        vocab_size, max_text_len: language tokens (hashed words -> learned embeddings,
            padded to ``max_text_len`` so every later slot has a fixed sequence index).
        use_state: add one ``observation.state`` token to the context group.
        latent_target: see the module docstring.
        latent_arms: wrist cameras whose future frames make the target (per arm).
        num_future_frames: F, future frames per arm at offsets ``f * chunk_size / F``.
        latent_tokens: target tokens per frame and arm (the encoder's R, or the pooled 16).
        latent_token_dim: width of one target token (the encoder's D).
        latent_group: consecutive target tokens merged into one latent token of the
            backbone (1 = the paper's one token per register).
        lambda_lat: weight of the latent flow loss (Eq. 2).
        mask, rope, ffn: see the module docstring.
        time_alpha, time_beta, time_s: Beta(alpha, beta) flow-time sampler (§III-E).
        num_inference_steps: K Euler steps (§III-E: 4).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            **FLOW_HEAD_REMEDY,  # the proprioception remedy (wamlab.policy)
            "chunk_size": 8,
            "n_action_steps": 4,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 64,
            "patch_size": 16,
            "patch_hidden": 64,
            "dim": 96,
            "n_layers": 3,
            "n_heads": 3,
            "ffn_ratio": 2.0,
            "qk_norm": True,
            "vocab_size": 1024,
            "max_text_len": 12,
            "use_state": True,
            "latent_tokens": 16,
            "latent_token_dim": 96,
            "latent_group": 8,
        },
        "paper": {
            "chunk_size": 8,
            "n_action_steps": 8,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 256,
            "patch_size": 16,
            "patch_hidden": 1024,
            "dim": 2048,
            "n_layers": 20,
            "n_heads": 16,
            "ffn_ratio": 3.0,
            "qk_norm": True,
            "vocab_size": 151936,
            "max_text_len": 64,
            "use_state": False,
            "latent_tokens": 16,
            "latent_token_dim": 2048,
            "latent_group": 1,
        },
        "test": {
            "chunk_size": 4,
            "n_action_steps": 2,
            "action_dim": 3,
            "state_dim": 5,
            "cameras": ("head", "wrist_left"),
            "image_size": 16,
            "patch_size": 8,
            "patch_hidden": 8,
            "dim": 32,
            "n_layers": 2,
            "n_heads": 2,
            "ffn_ratio": 2.0,
            "vocab_size": 64,
            "max_text_len": 4,
            "latent_arms": ("wrist_left", "wrist_right"),
            "num_future_frames": 2,
            "latent_tokens": 4,
            "latent_token_dim": 6,
            "latent_group": 2,
        },
    }

    name: str = "last"
    chunk_size: int = 8
    n_action_steps: int = 4
    cameras: tuple[str, ...] = ("head", "wrist_left", "wrist_right")
    image_size: int = 64
    patch_size: int = 16
    patch_hidden: int = 64
    dim: int = 96
    n_layers: int = 3
    n_heads: int = 3
    ffn_ratio: float = 2.0
    qk_norm: bool = True
    vocab_size: int = 1024
    max_text_len: int = 12
    use_state: bool = True
    latent_target: str = "geometry_registers"
    latent_arms: tuple[str, ...] = ("wrist_left", "wrist_right")
    num_future_frames: int = 4
    latent_tokens: int = 16
    latent_token_dim: int = 96
    latent_group: int = 8
    lambda_lat: float = 0.1
    mask: str = "decoupled"
    rope: str = "4d"
    ffn: str = "moe"
    time_alpha: float = 1.5
    time_beta: float = 1.0
    time_s: float = 0.999
    num_inference_steps: int = 4

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("image_size", "patch_size", "patch_hidden", "dim", "n_layers", "n_heads",
                  "vocab_size", "max_text_len", "num_future_frames", "latent_tokens",
                  "latent_token_dim", "latent_group", "num_inference_steps"):
            self._check_int(f, minimum=1)
        if self.vocab_size < 2:
            raise ValueError(f"{self._where('vocab_size')} must be >= 2 (id 0 is padding), got {self.vocab_size}")
        if self.patch_size % 2 != 0:
            raise ValueError(f"{self._where('patch_size')} must be even (two conv layers: p/2 then 2), "
                             f"got {self.patch_size}")
        if self.image_size % self.patch_size != 0:
            raise ValueError(f"{self._where('image_size')} ({self.image_size}) must be divisible by "
                             f"patch_size ({self.patch_size})")
        if self.dim % self.n_heads != 0:
            raise ValueError(f"{self._where('dim')} ({self.dim}) must be divisible by n_heads ({self.n_heads})")
        head_dim = self.dim // self.n_heads
        need = {"4d": 8, "3d": 6, "2d": 4, "1d": 2}.get(self.rope, 2)
        if head_dim % 2 != 0 or head_dim < need:
            raise ValueError(f"{self._where('dim')}/n_heads = head dim {head_dim} must be even and >= {need} "
                             f"for rope={self.rope!r}")
        self._check_float("ffn_ratio", minimum=1e-6)
        self._check_float("lambda_lat", minimum=0.0)
        self._check_float("time_alpha", minimum=1e-6)
        self._check_float("time_beta", minimum=1e-6)
        self._check_float("time_s", minimum=1e-6, maximum=1.0)
        for f in ("qk_norm", "use_state"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{self._where(f)} must be a bool, got {getattr(self, f)!r}")
        self._check_choice("latent_target", LATENT_TARGETS)
        self._check_choice("mask", MASKS)
        self._check_choice("rope", ROPES)
        self._check_choice("ffn", FFNS)
        if self.use_state and self.state_dim == 0:
            raise ValueError(f"{self._where('use_state')} is True but state_dim is 0")
        if not self.cameras:
            raise ValueError(f"{self._where('cameras')} must name at least one camera (the context is visual)")
        if self.chunk_size % self.num_future_frames != 0:
            raise ValueError(f"{self._where('num_future_frames')} ({self.num_future_frames}) must divide "
                             f"chunk_size ({self.chunk_size}): offsets are f * H / F")
        if self.latent_tokens % self.latent_group != 0:
            raise ValueError(f"{self._where('latent_group')} ({self.latent_group}) must divide "
                             f"latent_tokens ({self.latent_tokens})")
        if isinstance(self.latent_arms, str) or not isinstance(self.latent_arms, tuple) or not self.latent_arms:
            raise ValueError(f"{self._where('latent_arms')} must be a non-empty tuple of wrist cameras, "
                             f"got {self.latent_arms!r}")

    # -- derived sizes
    @property
    def has_latent(self) -> bool:
        return self.latent_target != "none"

    @property
    def head_dim(self) -> int:
        return self.dim // self.n_heads

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def future_offsets(self) -> tuple[int, ...]:
        """``delta_f = f * H / F`` for ``f = 1..F`` (§III-D.2: {2, 4, 6, 8} for H = 8, F = 4)."""
        step = self.chunk_size // self.num_future_frames
        return tuple(step * f for f in range(1, self.num_future_frames + 1))

    @property
    def latent_tokens_per_frame(self) -> int:
        """Backbone latent tokens per (arm, frame): ``latent_tokens / latent_group``."""
        return self.latent_tokens // self.latent_group

    @property
    def latent_in_dim(self) -> int:
        """Width of one backbone latent token's target: ``latent_group * latent_token_dim``."""
        return self.latent_group * self.latent_token_dim

    @property
    def num_latent_tokens(self) -> int:
        """Latent tokens of one sample: arms x F x tokens per frame (0 without a target)."""
        if not self.has_latent:
            return 0
        return len(self.latent_arms) * self.num_future_frames * self.latent_tokens_per_frame
