"""Config of RISE (Kee et al., "Responsibility-Induced Specialized Experts"), with presets.

Every field maps to a quantity of the paper (section / equation in brackets); see
:mod:`wamlab.models.rise.model` for the architecture and :mod:`wamlab.models.rise.losses`
for the objectives.

Presets:
    ``"cpu"``: 64 px head camera through the frozen ``semantic`` encoder (the stand-in for
        GR00T's Eagle VLM vision tower, 64 patch tokens + CLS of width 96), MiniLM
        instruction tokens, a one-layer width-64 backbone and two 2-layer width-64 DiT
        experts; K = 4 Euler steps, 16-step chunks (8 executed).
    ``"paper"``: RISE's sizes where the paper states them (Sec. IV-A, V-A): GR00T N1.5's
        action head replicated M = 2 times (16 DiT blocks of width 1536 = 32 heads x 48,
        cross-attention in every other block), chunk 16, K = 4, Beta(1.5, 1) times with
        s = 0.999; the Eagle VLM is replaced by the frozen ``paper`` semantic encoder
        (224 px) + MiniLM tokens through 4 backbone layers of the DiT width (GR00T's
        backbone tokens are 2048-d; here they are 1536-d).
    ``"test"``: tiny and self-contained (trainable conv tokens, hashing text encoder) for
        unit tests: no cached encoder needed.

The paper gives no values for beta, alpha, delta, the warm-up length, the moving-average
window or the loss weights; the defaults here are ours (chosen on the cpu task, see the
study notebook ``05_gating_transitions``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import FLOW_HEAD_REMEDY, PolicyConfig

__all__ = ["TRAINING_MODES", "RISEConfig"]

TRAINING_MODES = ("rise", "no_warmup", "energy_only")
"""``"rise"``: energy-guided warm-up (Eq. 21) for ``warmup_steps``, then the main
objective (Eq. 22). ``"no_warmup"``: Eq. 22 from the first step ("RISE w/o warm-up",
Sec. V-D; also the single-expert baseline, where it is plain flow matching).
``"energy_only"``: Eq. 21 for the whole schedule ("RISE (energy-guided only)")."""


@dataclasses.dataclass
class RISEConfig(PolicyConfig):
    """RISE policy config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        vision: ``"semantic"``: the frozen ``semantic`` encoder of
            :mod:`wamlab.encoders.registry` (preset ``encoder_preset``) gives the image
            tokens; ``"conv"``: a small trainable :class:`~wamlab.nn.vision.ConvEncoder`
            grid (tests; no cached encoder needed).
        encoder_preset: preset of the frozen encoder.
        image_size, vision_width: the conv encoder (``vision="conv"``).
        text_encoder: instruction tokens (:func:`wamlab.encoders.text.get_text_encoder`
            kind: ``"minilm"``, ``"hashing"``, ``"auto"``); None: no instruction
            (then transitions cannot change the behaviour).
        dim, n_heads, ffn_ratio: width of backbone and experts.
        n_backbone_layers: self-attention layers over [state, image, text] tokens: the
            shared backbone ``z_t = f_VLM(l, o_t)`` (Eq. 8).
        n_experts: ``M`` DiT experts (Eq. 9); 1 is the single-expert GR00T baseline.
        n_expert_layers: DiT blocks per expert; ``interleave``: only every other block
            cross-attends to ``z_t`` (GR00T).
        meta_hidden: hidden width of the meta-controller MLP (Eq. 10).
        beta: sparsemax temperature of the responsibilities (Eq. 14), in units of the
            per-element flow loss (:func:`wamlab.nn.flow.flow_loss`, mean over the chunk).
        alpha: sharpness of the energy pseudo-responsibility (Eq. 17).
        energy_lower_center: centre of the lower-body energy (Eq. 17's ``mu^lower``):
            ``"zero"`` (the standing command; see :mod:`wamlab.models.rise.losses`) or
            ``"mean"`` (the dataset mean, the paper's literal choice).
        energy_upper_center: centre of the upper-body energy: ``"chunk_start"`` (arm
            motion within the chunk; see :mod:`wamlab.models.rise.losses`) or ``"mean"``
            (the dataset mean, the paper's literal choice).
        upper_dims, lower_dims: ``[start, stop)`` of the upper-body (joints + hands) and
            lower-body (locomotion command) parts of the action (Eq. 5; the sim's
            ``"joint"`` layout: 0..13 and 13..16).
        warmup_steps: optimizer steps of the energy-guided warm-up (Eq. 21).
        training_mode: one of :data:`TRAINING_MODES`.
        lambda_exp, lambda_meta, lambda_align: loss weights (Eq. 21-22).
        align_eps: floor of the responsibilities inside the KL of Eq. 20 (sparsemax
            gives exact zeros, where ``log r`` is -inf).
        n_noise: (tau, eps) draws per sample for the expectation of Eq. 13.
        time_alpha, time_beta, time_s: ``xi ~ Beta(alpha, beta)``, ``tau' = s (1 - xi)``
            in RISE's convention (Sec. IV-B) = ``tau = (1 - s) + s xi`` in wamlab's.
        num_inference_steps: K Euler steps (Eq. 12; K = 4).
        transition_delta: confidence threshold delta in (0.5, 1) (Eq. 23).
        transition_window: length of the moving average of the manipulation gate (Sec. IV-C).
        locomotion_expert: index of the locomotion expert (0 in the paper); the transition
            signal is the gate of the other one (``1 - g^(loco)`` for M = 2).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            **FLOW_HEAD_REMEDY,  # the proprioception remedy (wamlab.policy)
            "chunk_size": 16,
            "n_action_steps": 8,
            "action_dim": 16,
            "state_dim": 35,
            "cameras": ("head",),
            "vision": "semantic",
            "encoder_preset": "cpu",
            "text_encoder": "auto",
            "dim": 64,
            "n_heads": 4,
            "n_backbone_layers": 1,
            "n_expert_layers": 2,
            "meta_hidden": 64,
        },
        "paper": {
            "chunk_size": 16,
            "n_action_steps": 16,
            "action_dim": 16,
            "state_dim": 35,
            "cameras": ("head",),
            "vision": "semantic",
            "encoder_preset": "paper",
            "image_size": 224,
            "text_encoder": "minilm",
            "dim": 1536,
            "n_heads": 32,
            "n_backbone_layers": 4,
            "n_expert_layers": 16,
            "interleave": True,
            "meta_hidden": 1024,
        },
        "test": {
            "chunk_size": 4,
            "n_action_steps": 2,
            "action_dim": 16,
            "state_dim": 35,
            "cameras": ("head",),
            "vision": "conv",
            "image_size": 32,
            "vision_width": 8,
            "text_encoder": "hashing",
            "dim": 32,
            "n_heads": 2,
            "n_backbone_layers": 1,
            "n_expert_layers": 1,
            "meta_hidden": 16,
            "warmup_steps": 2,
        },
    }

    name: str = "rise"
    action_dim: int = 16
    state_dim: int = 35
    vision: str = "semantic"
    encoder_preset: str = "cpu"
    image_size: int = 64
    vision_width: int = 16
    text_encoder: str | None = "auto"
    dim: int = 64
    n_heads: int = 4
    ffn_ratio: float = 4.0
    n_backbone_layers: int = 1
    n_experts: int = 2
    n_expert_layers: int = 2
    interleave: bool = False
    meta_hidden: int = 64
    beta: float = 0.05
    alpha: float = 2.0
    energy_lower_center: str = "zero"
    energy_upper_center: str = "chunk_start"
    upper_dims: tuple[int, int] = (0, 13)
    lower_dims: tuple[int, int] = (13, 16)
    warmup_steps: int = 300
    training_mode: str = "rise"
    lambda_exp: float = 1.0
    lambda_meta: float = 0.1
    lambda_align: float = 0.1
    align_eps: float = 1e-4
    n_noise: int = 1
    time_alpha: float = 1.5
    time_beta: float = 1.0
    time_s: float = 0.999
    num_inference_steps: int = 4
    transition_delta: float = 0.7
    transition_window: int = 5
    locomotion_expert: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_choice("vision", ("semantic", "conv"))
        if not isinstance(self.encoder_preset, str) or not self.encoder_preset:
            raise ValueError(f"{self._where('encoder_preset')} must be a preset name, got {self.encoder_preset!r}")
        self._check_int("image_size", minimum=8)
        self._check_int("vision_width", minimum=1)
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        self._check_int("dim", minimum=2)
        self._check_int("n_heads", minimum=1)
        if self.dim % self.n_heads or self.dim % 2:
            raise ValueError(f"{self._where('dim')} ({self.dim}) must be even and divisible by "
                             f"n_heads ({self.n_heads})")
        self._check_float("ffn_ratio", minimum=1e-3)
        self._check_int("n_backbone_layers", minimum=0)
        self._check_int("n_experts", minimum=1)
        self._check_int("n_expert_layers", minimum=1)
        if not isinstance(self.interleave, bool):
            raise ValueError(f"{self._where('interleave')} must be a bool, got {self.interleave!r}")
        self._check_int("meta_hidden", minimum=1)
        self._check_float("beta", minimum=1e-12)
        self._check_float("alpha", minimum=1e-12)
        self._check_choice("energy_lower_center", ("zero", "mean"))
        self._check_choice("energy_upper_center", ("chunk_start", "mean"))
        for f in ("upper_dims", "lower_dims"):
            v = getattr(self, f)
            if (not isinstance(v, tuple) or len(v) != 2 or not all(isinstance(i, int) for i in v)
                    or not 0 <= v[0] < v[1] <= self.action_dim):
                raise ValueError(f"{self._where(f)} must be (start, stop) with 0 <= start < stop <= "
                                 f"action_dim ({self.action_dim}), got {v!r}")
        self._check_int("warmup_steps", minimum=0)
        self._check_choice("training_mode", TRAINING_MODES)
        if self.training_mode != "no_warmup" and self.n_experts != 2:
            raise ValueError(f"{self._where('training_mode')} {self.training_mode!r} uses the two-class "
                             f"energy pseudo-responsibility of Eq. 17, which needs n_experts == 2 "
                             f"(got {self.n_experts}); use training_mode='no_warmup'")
        for f in ("lambda_exp", "lambda_meta", "lambda_align"):
            self._check_float(f, minimum=0.0)
        self._check_float("align_eps", minimum=1e-12, maximum=0.5)
        self._check_int("n_noise", minimum=1)
        self._check_float("time_alpha", minimum=1e-6)
        self._check_float("time_beta", minimum=1e-6)
        self._check_float("time_s", minimum=1e-6, maximum=1.0)
        self._check_int("num_inference_steps", minimum=1)
        self._check_float("transition_delta", minimum=0.5, maximum=1.0)
        if not 0.5 < self.transition_delta < 1.0:
            raise ValueError(f"{self._where('transition_delta')} must be in (0.5, 1), got {self.transition_delta}")
        self._check_int("transition_window", minimum=1)
        self._check_int("locomotion_expert", minimum=0)
        if self.locomotion_expert >= self.n_experts:
            raise ValueError(f"{self._where('locomotion_expert')} ({self.locomotion_expert}) must be < "
                             f"n_experts ({self.n_experts})")
