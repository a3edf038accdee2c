"""Config of MIMO (:mod:`wamlab.models.mimo.model`), with its presets.

MIMO (paper: ``mimo_mobile-manipulation-cvae.md``) is a CVAE: an ECM-Net encoder
``q(z | s_t, a_{t:t+K})`` (§III-B.2) and an MRF-Net decoder ``p(a_{t:t+K} | s_t, i_t, z)``
(§III-B.3), trained with ``L1 + beta * KL`` (ACT weighting, beta = 10) and run at
inference with ``z = 0`` and temporal ensembling (Alg. 2).

Variants (for the Table I ablation rows and the encoder ablation):

* ``encoder``: ``"ecm"`` (the paper's ECM-Net), ``"softmax"`` (ACT's quadratic
  self-attention encoder), ``"fastformer"`` (Wu et al. 2021 additive attention with a
  global key as well), ``"swiftformer"`` (Shaker et al. 2023 efficient additive
  attention: L2-normalised scores, no normalisation after the projection);
* ``decoder``: ``"mrf"`` (MRF-Net, GRF/LRF dual-path attention) or ``"act"`` (ACT's
  plain global self-attention over the same tokens).

"ECM-Net only" = ``encoder="ecm", decoder="act"``; "MRF-Net only" =
``encoder="softmax", decoder="mrf"``; MIMO = ``encoder="ecm", decoder="mrf"``.

Presets:
    ``"cpu"``: the head camera at 64 px (8 x 8 feature grid), width 60 with **5** heads so
        that every alpha of the Fig. 7 grid {0, 0.2, ..., 1} gives a distinct head split
        (``n_grf = round(alpha * 5)`` = 0..5), alpha 0.4, k 6, one ECM layer, two MRF
        layers, two decoder layers (ACT's cpu preset: width 64, 2 + 2 + 2 layers), temporal
        ensembling with m = 0.01 (one chunk per control step).
    ``"paper"``: MIMO §IV: three cameras (head, both wrists), ACT's sizes (width 512,
        feed-forward 3200, 4 encoder / 7 decoder layers in ACT's reference code; here 4
        MRF layers and 7 decoder layers), 10 heads (so that alpha = 0.4 is exactly 4 heads),
        latent 32, chunk K = 100 (ACT's default), alpha 0.4, k 6 (Table II), dropout 0.1,
        the same conv encoders as wamlab's ACT paper preset (256 px, width 64, an 8 x 8
        grid per camera) so that Table III compares like with like. Width 510 = 10 x 51
        (ACT: 512 = 8 x 64).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import PolicyConfig

__all__ = ["DECODERS", "ENCODERS", "MIMOConfig"]

ENCODERS = ("ecm", "softmax", "fastformer", "swiftformer")
DECODERS = ("mrf", "act")


@dataclasses.dataclass
class MIMOConfig(PolicyConfig):
    """MIMO config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        encoder, decoder: the variants (see the module docstring).
        image_size, vision_width, share_vision: the per-camera ResNet-style
            :class:`~wamlab.nn.vision.ConvEncoder` (independent weights unless shared).
        dim, n_heads, ffn_dim: width, attention heads, feed-forward width.
        n_encoder_layers: ECM-Net (or variant) layers.
        n_mrf_layers: MRF-Net attention-encoder layers over the fused token map.
        n_decoder_layers: transformer decoder layers (fixed positional queries).
        latent_dim: size of ``z``.
        kl_weight: beta of ``L1 + beta * KL`` (ACT / MIMO: 10).
        alpha: receptive-field fusion ratio: ``round(alpha * n_heads)`` heads go to the GRF
            path, the rest to the LRF path (§III-B.3, Fig. 7).
        window: ``k``, side of the non-overlapping LRF windows on the 2-D token map.
        grf_pool: side of the average pooling that reduces the GRF keys / values
            (1 = plain global attention over every token).
        conv_kernel: kernel of the ECM-Net temporal convolution (odd).
        state_split: sizes of the state slices embedded as separate tokens ``X_q, X_g,
            X_b`` (joint state, gripper, base); they must sum to ``state_dim``; ``()`` =
            one state token. The cpu/paper presets use wamlab's 35-d G1 proprioception:
            22 joint (positions + velocities), 2 hand closure, 11 base / body (gravity,
            base linear and angular velocity, gait phase).
        dropout: dropout on the token embeddings entering each stack.
        text_encoder: ``None`` (MIMO's inputs: no instruction), ``"minilm"``, ``"hashing"``
            or ``"auto"`` (:mod:`wamlab.encoders.text`): the instruction's sentence
            embedding becomes one more token ``X_l`` before ``X_z``. A labelled deviation:
            MIMO leaves language to future work (§VI, "add language for cross-task
            generalization"); wamlab's PutInBowl names its target only in the instruction.
            Both presets keep MIMO's ``None``.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            "chunk_size": 16,
            "n_action_steps": 1,
            "temporal_ensemble_m": 0.01,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "dim": 60,
            "n_heads": 5,
            "ffn_dim": 240,
            "n_encoder_layers": 1,
            "n_mrf_layers": 2,
            "n_decoder_layers": 2,
            "latent_dim": 16,
            "state_dim": 35,
            "action_dim": 16,
            "state_split": (22, 2, 11),
        },
        "paper": {
            "chunk_size": 100,
            "n_action_steps": 1,
            "temporal_ensemble_m": 0.01,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 256,
            "vision_width": 64,
            "dim": 510,
            "n_heads": 10,
            "ffn_dim": 3200,
            "n_encoder_layers": 4,
            "n_mrf_layers": 4,
            "n_decoder_layers": 7,
            "latent_dim": 32,
            "dropout": 0.1,
            "state_dim": 35,
            "action_dim": 16,
            "state_split": (22, 2, 11),
        },
        "test": {
            "chunk_size": 4,
            "n_action_steps": 1,
            "temporal_ensemble_m": 0.01,
            "action_dim": 3,
            "state_dim": 5,
            "cameras": ("head",),
            "image_size": 16,
            "vision_width": 4,
            "dim": 20,
            "n_heads": 5,
            "ffn_dim": 32,
            "n_encoder_layers": 1,
            "n_mrf_layers": 1,
            "n_decoder_layers": 1,
            "latent_dim": 4,
            "window": 2,
            "state_split": (3, 1, 1),
            "device": "cpu",
        },
    }

    name: str = "mimo"
    chunk_size: int = 16
    n_action_steps: int = 1
    temporal_ensemble_m: float | None = 0.01
    encoder: str = "ecm"
    decoder: str = "mrf"
    image_size: int = 64
    vision_width: int = 16
    share_vision: bool = False
    dim: int = 60
    n_heads: int = 5
    ffn_dim: int = 240
    n_encoder_layers: int = 1
    n_mrf_layers: int = 1
    n_decoder_layers: int = 1
    latent_dim: int = 16
    kl_weight: float = 10.0
    alpha: float = 0.4
    window: int = 6
    grf_pool: int = 2
    conv_kernel: int = 3
    state_split: tuple[int, ...] = ()
    dropout: float = 0.0
    text_encoder: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_choice("encoder", ENCODERS)
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        self._check_choice("decoder", DECODERS)
        for f in ("image_size", "vision_width", "dim", "n_heads", "ffn_dim", "n_decoder_layers",
                  "n_encoder_layers", "latent_dim", "window", "grf_pool", "conv_kernel"):
            self._check_int(f, minimum=1)
        self._check_int("n_mrf_layers", minimum=0)
        if self.dim % self.n_heads:
            raise ValueError(f"{self._where('dim')} ({self.dim}) must be divisible by n_heads ({self.n_heads})")
        if self.dim % 2:
            raise ValueError(f"{self._where('dim')} must be even (2-D sin-cos positions), got {self.dim}")
        if self.conv_kernel % 2 != 1:
            raise ValueError(f"{self._where('conv_kernel')} must be odd, got {self.conv_kernel}")
        self._check_float("alpha", minimum=0.0, maximum=1.0)
        self._check_float("kl_weight", minimum=0.0)
        self._check_float("dropout", minimum=0.0, maximum=0.99)
        if not isinstance(self.share_vision, bool):
            raise ValueError(f"{self._where('share_vision')} must be a bool, got {self.share_vision!r}")
        if not isinstance(self.state_split, tuple) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 1 for s in self.state_split
        ):
            raise ValueError(f"{self._where('state_split')} must be a tuple of positive ints, got {self.state_split!r}")
        if self.state_split and sum(self.state_split) != self.state_dim:
            raise ValueError(f"{self._where('state_split')} {self.state_split} sums to {sum(self.state_split)}, "
                             f"but state_dim is {self.state_dim} (use () for one state token)")
        if self.state_dim == 0:
            raise ValueError(f"{self._where('state_dim')} must be >= 1: MIMO's encoder reads the state")

    @property
    def n_grf_heads(self) -> int:
        """Heads of the GRF path: ``round(alpha * n_heads)`` (halves round up)."""
        return int(self.alpha * self.n_heads + 0.5)

    @property
    def n_lrf_heads(self) -> int:
        return self.n_heads - self.n_grf_heads
