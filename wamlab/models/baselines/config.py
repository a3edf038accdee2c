"""Config of the BC baseline (:mod:`wamlab.models.baselines.bc`), with its presets.

FLOMO (Sec. 4.2-4.3) compares against "BC": a policy of ~20M parameters trained on
robot data only, with no prediction target besides the action chunk. wamlab's BC keeps
that role: it regresses the chunk ``a_{t:t+H}`` from the current state and images
(one small conv encoder per camera, a state MLP, an MLP trunk) with an L1 or MSE loss.

Presets:
    ``"cpu"``:   64 px images from the head camera, ~0.24M parameters (for 14-d actions,
                 20-d state), small enough to train on the 2-core CPU.
    ``"paper"``: FLOMO's setting where the paper states it: 3 cameras (head, both
                 wrists), 256 px inputs (FLOMO App. "All inputs are processed at
                 256x256"), chunks of T = 16 actions all executed before re-planning
                 (Sec. 3, "The robot executes the full predicted chunk of T = 16
                 actions"), the instruction embedded by MiniLM, and ~20M parameters
                 ("a 20M behavior-cloning (BC) baseline"). FLOMO's BC is its own video
                 backbone reduced to 8 layers; this one is a conv + MLP regressor of the
                 same size (20.1M for 14-d actions and 20-d state), not that architecture.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from wamlab.policy import FLOW_HEAD_REMEDY, PolicyConfig

__all__ = ["BCConfig"]


@dataclasses.dataclass
class BCConfig(PolicyConfig):
    """BC baseline config (fields of :class:`PolicyConfig` plus the ones below).

    Attributes:
        image_size: side images are resized to before the conv encoder.
        vision_width: channels of the first conv stage (later stages up to 4x).
        vision_out_dim: feature size per camera.
        pooling: ``"spatial_softmax"`` or ``"avg"`` (see :mod:`wamlab.nn.vision`).
        num_keypoints: spatial-softmax maps per camera.
        share_vision: one encoder for all cameras instead of one per camera.
        state_hidden: width of the state MLP (2 layers).
        hidden_dim, n_layers: the trunk MLP (``n_layers`` hidden layers).
        dropout: dropout in the trunk.
        loss: ``"l1"`` (ACT / MIMO) or ``"mse"``; both are reported in the metrics.
        text_encoder: ``None`` (no instruction), ``"minilm"`` or ``"hashing"`` (see
            :mod:`wamlab.encoders.text`); ``"auto"`` is MiniLM when installed.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            "chunk_size": 16,
            "n_action_steps": 8,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "vision_out_dim": 64,
            "num_keypoints": 16,
            "state_hidden": 64,
            "hidden_dim": 256,
            "n_layers": 2,
            "text_encoder": None,
        },
        "paper": {
            "chunk_size": 16,
            "n_action_steps": 16,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 256,
            "vision_width": 64,
            "vision_out_dim": 512,
            "num_keypoints": 64,
            "state_hidden": 512,
            "hidden_dim": 1536,
            "n_layers": 3,
            "dropout": 0.1,
            "text_encoder": "minilm",
        },
    }

    name: str = "bc"
    image_size: int = 64
    vision_width: int = 16
    vision_out_dim: int = 64
    pooling: str = "spatial_softmax"
    num_keypoints: int = 16
    share_vision: bool = False
    state_hidden: int = 64
    hidden_dim: int = 256
    n_layers: int = 2
    dropout: float = 0.0
    loss: str = "l1"
    text_encoder: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("image_size", "vision_width", "vision_out_dim", "num_keypoints", "state_hidden", "hidden_dim"):
            self._check_int(f, minimum=1)
        self._check_int("n_layers", minimum=0)
        self._check_float("dropout", minimum=0.0, maximum=1.0)
        self._check_choice("pooling", ("spatial_softmax", "avg"))
        self._check_choice("loss", ("l1", "mse"))
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        if not isinstance(self.share_vision, bool):
            raise ValueError(f"{self._where('share_vision')} must be a bool, got {self.share_vision!r}")


# ----------------------------------------------------------------------------------
# MIMO's baselines (ACT, Diffusion Policy, BeT) and the GR00T-style flow DiT head
# (RISE / Being-M0.7). Each config below states where its "paper" numbers come from.


class _BaselineChecks:
    """Validation shared by the configs below (no fields of its own)."""

    def _check_vision_fields(self) -> None:
        for f in ("image_size", "vision_width"):
            self._check_int(f, minimum=1)
        if not isinstance(self.share_vision, bool):
            raise ValueError(f"{self._where('share_vision')} must be a bool, got {self.share_vision!r}")

    def _check_width(self, dim_field: str, heads_field: str, *, even: bool = True) -> None:
        self._check_int(dim_field, minimum=1)
        self._check_int(heads_field, minimum=1)
        dim, heads = getattr(self, dim_field), getattr(self, heads_field)
        if dim % heads != 0:
            raise ValueError(
                f"{self._where(dim_field)} ({dim}) must be divisible by {heads_field} ({heads})"
            )
        if even and dim % 2 != 0:
            raise ValueError(f"{self._where(dim_field)} must be even (2-D sin-cos positions), got {dim}")

    def _check_bool(self, field: str) -> None:
        if not isinstance(getattr(self, field), bool):
            raise ValueError(f"{self._where(field)} must be a bool, got {getattr(self, field)!r}")


@dataclasses.dataclass
class ACTConfig(_BaselineChecks, PolicyConfig):
    """ACT (Zhao et al. 2023, "Action Chunking with Transformers"), MIMO's strongest baseline.

    Attributes:
        image_size, vision_width, share_vision: the per-camera :class:`ConvEncoder`
            whose spatial grid becomes the image tokens (ACT: a ResNet18 per camera).
        dim, n_heads, ffn_dim: transformer width, heads, feed-forward width.
        n_encoder_layers: self-attention layers over [z, state, image tokens].
        n_decoder_layers: decoder layers (self-attention over the queries +
            cross-attention to the encoder output).
        n_vae_encoder_layers: layers of the CVAE encoder over [CLS, state, actions].
        latent_dim: size of the style variable ``z``.
        kl_weight: ``beta`` of ``L1 + beta * KL`` (ACT and MIMO: 10).
        dropout: dropout on the token embeddings entering each stack (wamlab's
            TransformerBlock has no internal dropout; ACT drops out inside its layers).
        use_vae: False trains a plain regressor (z = 0 always, ``kl`` = 0).
        text_encoder: ``None`` (ACT's inputs: no instruction), ``"minilm"``, ``"hashing"``
            or ``"auto"`` (:mod:`wamlab.encoders.text`): the instruction's token features
            join the transformer encoder's input after the image tokens. A labelled
            deviation from ACT, for tasks whose target is named only in the instruction
            (PutInBowl: the apple or the cup); language-conditioned ACT is MT-ACT's
            (Bharadhwaj et al. 2023, RoboAgent). Both presets keep ACT's ``None``.

    Presets:
        ``"cpu"``: 64 px head camera, width 64, 2+2+2 layers, chunk 16 executed with
            temporal ensembling (m = 0.01, as ACT's inference); 0.42M parameters.
        ``"paper"``: ACT's hyperparameters (Zhao et al. 2023, App. table of ACT
            hyperparameters and its reference code): chunk 100, 4 encoder and 7 decoder
            layers, width 512, 8 heads, feed-forward 3200, latent 32, KL weight 10,
            dropout 0.1, temporal ensembling with ``k = 0.01`` every step. MIMO (Table II)
            trains it with lr 1e-5, batch 16 (a TrainConfig matter). wamlab's conv encoder
            (width 64, 256 px, three cameras) stands in for ACT's ResNet18s. 83.3M
            parameters (10.4M of them vision; ACT reports ~80M, MIMO Table III 106M).

    Parameter counts are for 14-d actions and a 20-d state.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            "chunk_size": 16,
            "n_action_steps": 1,
            "temporal_ensemble_m": 0.01,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "dim": 64,
            "n_heads": 4,
            "ffn_dim": 256,
            "n_encoder_layers": 2,
            "n_decoder_layers": 2,
            "n_vae_encoder_layers": 2,
            "latent_dim": 16,
            "kl_weight": 10.0,
            "dropout": 0.0,
        },
        "paper": {
            "chunk_size": 100,
            "n_action_steps": 1,
            "temporal_ensemble_m": 0.01,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 256,
            "vision_width": 64,
            "dim": 512,
            "n_heads": 8,
            "ffn_dim": 3200,
            "n_encoder_layers": 4,
            "n_decoder_layers": 7,
            "n_vae_encoder_layers": 4,
            "latent_dim": 32,
            "kl_weight": 10.0,
            "dropout": 0.1,
        },
    }

    name: str = "act"
    image_size: int = 64
    vision_width: int = 16
    share_vision: bool = False
    dim: int = 64
    n_heads: int = 4
    ffn_dim: int = 256
    n_encoder_layers: int = 2
    n_decoder_layers: int = 2
    n_vae_encoder_layers: int = 2
    latent_dim: int = 16
    kl_weight: float = 10.0
    dropout: float = 0.0
    use_vae: bool = True
    text_encoder: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_vision_fields()
        self._check_width("dim", "n_heads")
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        self._check_int("ffn_dim", minimum=1)
        self._check_int("n_encoder_layers", minimum=0)
        self._check_int("n_decoder_layers", minimum=1)
        self._check_int("n_vae_encoder_layers", minimum=1)
        self._check_int("latent_dim", minimum=1)
        self._check_float("kl_weight", minimum=0.0)
        self._check_float("dropout", minimum=0.0, maximum=0.99)
        self._check_bool("use_vae")


@dataclasses.dataclass
class DiffusionConfig(_BaselineChecks, PolicyConfig):
    """Diffusion Policy (Chi et al. 2023), CNN variant, trained by flow matching.

    Attributes:
        n_obs_steps: observation frames the denoiser is conditioned on (``T_o``).
        image_size, vision_width, share_vision: per-camera :class:`ConvEncoder`.
        num_keypoints, vision_out_dim: its spatial-softmax keypoints and output size
            (Chi et al.: 32 keypoints -> 64 features per camera).
        down_dims: channels of the U-Net levels (``chunk_size`` must be divisible by
            ``2 ** (len(down_dims) - 1)``: one stride-2 downsampling between levels).
        kernel_size: temporal conv kernel (odd).
        n_groups: GroupNorm groups (divides every ``down_dims`` entry).
        time_embed_dim: size of the flow-time embedding (Chi: diffusion_step_embed_dim).
        film_scale: FiLM predicts scale and bias (True, Chi's ``cond_predict_scale``)
            or bias only.
        time_schedule: training time sampler of :mod:`wamlab.nn.flow` (``"uniform"``:
            DDPM draws its step uniformly).
        num_inference_steps, shift: Euler steps and timestep shift at inference.

    Presets:
        ``"cpu"``: 64 px head camera, U-Net (64, 128); 1.24M parameters.
        ``"paper"``: Chi et al.'s image U-Net (``train_diffusion_unet_image_workspace``,
            also LeRobot's defaults): ``T_o = 2``, horizon 16, 8 actions executed,
            ``down_dims = (512, 1024, 2048)``, kernel 5, 8 groups, step embedding 128,
            FiLM scale modulation, 32 keypoints; three cameras at 96 px (wamlab's conv
            encoder stands in for the GroupNorm ResNet18). DDPM's 100 denoising steps
            become 10 Euler steps of the flow ODE. 266.7M parameters (259.8M in the U-Net).

    Parameter counts are for 14-d actions and a 20-d state.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            **FLOW_HEAD_REMEDY,  # the proprioception remedy (wamlab.policy)
            "chunk_size": 16,
            "n_action_steps": 8,
            "n_obs_steps": 2,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "num_keypoints": 16,
            "vision_out_dim": 32,
            "down_dims": (64, 128),
            "kernel_size": 5,
            "n_groups": 8,
            "time_embed_dim": 64,
            "num_inference_steps": 10,
        },
        "paper": {
            "chunk_size": 16,
            "n_action_steps": 8,
            "n_obs_steps": 2,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 96,
            "vision_width": 64,
            "num_keypoints": 32,
            "vision_out_dim": 64,
            "down_dims": (512, 1024, 2048),
            "kernel_size": 5,
            "n_groups": 8,
            "time_embed_dim": 128,
            "num_inference_steps": 10,
        },
    }

    name: str = "diffusion"
    n_obs_steps: int = 2
    image_size: int = 64
    vision_width: int = 16
    share_vision: bool = False
    num_keypoints: int = 16
    vision_out_dim: int = 32
    down_dims: tuple[int, ...] = (64, 128)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 64
    film_scale: bool = True
    time_schedule: str = "uniform"
    num_inference_steps: int = 10
    shift: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_vision_fields()
        for f in ("n_obs_steps", "num_keypoints", "vision_out_dim", "n_groups", "num_inference_steps"):
            self._check_int(f, minimum=1)
        self._check_int("time_embed_dim", minimum=2)
        self._check_int("kernel_size", minimum=1)
        if self.kernel_size % 2 != 1:
            raise ValueError(f"{self._where('kernel_size')} must be odd, got {self.kernel_size}")
        if not isinstance(self.down_dims, tuple) or not self.down_dims or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in self.down_dims
        ):
            raise ValueError(f"{self._where('down_dims')} must be a non-empty tuple of ints >= 1, "
                             f"got {self.down_dims!r}")
        bad = [d for d in self.down_dims if d % self.n_groups]
        if bad:
            raise ValueError(f"{self._where('down_dims')} {bad} not divisible by n_groups={self.n_groups}")
        factor = 2 ** (len(self.down_dims) - 1)
        if self.chunk_size % factor:
            raise ValueError(
                f"{self._where('chunk_size')} ({self.chunk_size}) must be divisible by {factor} "
                f"(2 ** (len(down_dims) - 1) for down_dims={self.down_dims})"
            )
        self._check_bool("film_scale")
        self._check_choice("time_schedule", ("uniform", "beta"))
        self._check_float("shift", minimum=1e-6)


@dataclasses.dataclass
class FlowDiTConfig(_BaselineChecks, PolicyConfig):
    """Single-expert flow-matching DiT action head (GR00T N1.5 style; RISE's and
    Being-M0.7's "GR00T" baseline, and the trunk RISE's M experts copy).

    Attributes:
        image_size, vision_width, share_vision: per-camera :class:`ConvEncoder` whose
            grid cells become image tokens (GR00T: the Eagle VLM's tokens).
        dim, n_heads, n_layers, ffn_ratio: the DiT over [state, future, action] tokens.
        context_dim: width of the observation (context) tokens; None = ``dim``.
        n_context_layers: self-attention layers over the context tokens before the DiT
            (GR00T's ``vl_self_attention``).
        n_future_tokens: learned extra tokens in the DiT sequence (GR00T's "future tokens").
        conditioning: ``"cross"`` (observation tokens are cross-attention context, the
            state token is in the sequence, as GR00T) or ``"prefix"`` (every observation
            token is prepended to the sequence; no cross-attention).
        interleave: with ``"cross"``, only every other block (0, 2, ...) cross-attends
            (GR00T's ``interleave_self_attention``); False: every block does.
        qk_norm: RMSNorm on queries and keys.
        text_encoder: None (no instruction), ``"minilm"``, ``"hashing"`` or ``"auto"``;
            its token features join the context.
        time_schedule, time_alpha, time_beta, time_s: training time sampler
            (:func:`wamlab.nn.flow.sample_time`; default pi0 / GR00T Beta(1.5, 1), s = 0.999).
        num_inference_steps, shift: Euler steps (GR00T / RISE: K = 4) and timestep shift.

    Presets:
        ``"cpu"``: width 64, 4 blocks, 64 px head camera, no text; 0.46M parameters.
        ``"paper"``: GR00T N1.5's action head (NVIDIA Isaac-GR00T ``FlowmatchingActionHead``
            config, used unchanged by RISE Sec. IV-A): 16 DiT blocks, inner width 1536 =
            32 heads x 48, feed-forward x4, cross-attention in every other block to 2048-d
            backbone tokens that first pass 4 self-attention layers, 32 future tokens,
            action horizon 16, Beta(1.5, 1) times with s = 0.999, K = 4 Euler steps. The
            Eagle VLM is replaced by a 224 px conv encoder + MiniLM instruction tokens.
            1.04B parameters: 832M in the DiT (wamlab's adaLN-Zero blocks carry 6 or 9
            modulation vectors each and its cross-attention blocks also self-attend, so
            they are larger than GR00T's), 201M in the 4 context layers.

    Parameter counts are for 14-d actions and a 20-d state.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            **FLOW_HEAD_REMEDY,  # the proprioception remedy (wamlab.policy)
            "chunk_size": 16,
            "n_action_steps": 8,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "dim": 64,
            "n_heads": 4,
            "n_layers": 4,
            "n_future_tokens": 0,
            "n_context_layers": 0,
            "text_encoder": None,
        },
        "paper": {
            "chunk_size": 16,
            "n_action_steps": 16,
            "cameras": ("head",),
            "image_size": 224,
            "vision_width": 64,
            "dim": 1536,
            "n_heads": 32,
            "n_layers": 16,
            "context_dim": 2048,
            "n_context_layers": 4,
            "n_future_tokens": 32,
            "text_encoder": "minilm",
        },
    }

    name: str = "flow_dit"
    image_size: int = 64
    vision_width: int = 16
    share_vision: bool = False
    dim: int = 64
    n_heads: int = 4
    n_layers: int = 4
    ffn_ratio: float = 4.0
    context_dim: int | None = None
    n_context_layers: int = 0
    n_future_tokens: int = 0
    conditioning: str = "cross"
    interleave: bool = True
    qk_norm: bool = False
    text_encoder: str | None = None
    time_schedule: str = "beta"
    time_alpha: float = 1.5
    time_beta: float = 1.0
    time_s: float = 0.999
    num_inference_steps: int = 4
    shift: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_vision_fields()
        self._check_width("dim", "n_heads")
        self._check_int("n_layers", minimum=1)
        self._check_float("ffn_ratio", minimum=1e-3)
        if self.context_dim is not None:
            self._check_int("context_dim", minimum=2)
            if self.context_dim % 2 or self.context_dim % self.n_heads:
                raise ValueError(f"{self._where('context_dim')} ({self.context_dim}) must be even and "
                                 f"divisible by n_heads ({self.n_heads})")
        self._check_int("n_context_layers", minimum=0)
        self._check_int("n_future_tokens", minimum=0)
        self._check_choice("conditioning", ("cross", "prefix"))
        if self.conditioning == "prefix" and self.context_dim not in (None, self.dim):
            raise ValueError(f"{self._where('context_dim')} must be None (= dim) with conditioning='prefix'")
        self._check_bool("interleave")
        self._check_bool("qk_norm")
        self._check_choice("text_encoder", (None, "minilm", "hashing", "auto"))
        self._check_choice("time_schedule", ("uniform", "beta"))
        self._check_float("time_alpha", minimum=1e-6)
        self._check_float("time_beta", minimum=1e-6)
        self._check_float("time_s", minimum=1e-6, maximum=1.0)
        self._check_int("num_inference_steps", minimum=1)
        self._check_float("shift", minimum=1e-6)


@dataclasses.dataclass
class BeTConfig(_BaselineChecks, PolicyConfig):
    """Behavior Transformer (Shafiullah et al. 2022), MIMO's Table I baseline.

    Attributes:
        window: observation frames the causal transformer sees (BeT's context length).
        n_bins: ``k`` k-means action bins (fitted by :meth:`BeTPolicy.prepare`).
        image_size, vision_width, share_vision, num_keypoints, vision_out_dim: the
            per-camera :class:`ConvEncoder` (spatial softmax) giving one feature vector
            per camera and frame.
        dim, n_heads, n_layers, ffn_ratio: the causal (minGPT-style) transformer.
        dropout: dropout on the frame tokens.
        focal_gamma: focal-loss ``gamma`` on the bin logits (0 = cross-entropy).
        offset_loss_scale: weight of the offset MSE.
        temperature: softmax temperature of bin sampling at inference (0 = argmax).
        kmeans_iters, kmeans_seed: Lloyd iterations and seed of the k-means++ fit.

    Presets:
        ``"cpu"``: 2-frame window, 16 bins, width 64, 2 layers, chunk 16; 0.42M parameters.
        ``"paper"``: BeT's reference configs (notmahi/bet, ``mingpt_kitchen_best`` +
            ``k_means_kitchen_best`` + ``train_kitchen``): window 10, 64 bins, 6 layers,
            6 heads, width 120, focal gamma 2, offset loss scale 1000, one action per step
            (chunk 1); three cameras at 224 px (BeT used a frozen pretrained ResNet18,
            wamlab trains its conv encoder jointly). 11.6M parameters.

    Parameter counts are for 14-d actions and a 20-d state.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {
        "cpu": {
            "chunk_size": 16,
            "n_action_steps": 8,
            "window": 2,
            "n_bins": 16,
            "cameras": ("head",),
            "image_size": 64,
            "vision_width": 16,
            "num_keypoints": 16,
            "vision_out_dim": 32,
            "dim": 64,
            "n_heads": 4,
            "n_layers": 2,
            "dropout": 0.0,
            "offset_loss_scale": 100.0,
        },
        "paper": {
            "chunk_size": 1,
            "n_action_steps": 1,
            "window": 10,
            "n_bins": 64,
            "cameras": ("head", "wrist_left", "wrist_right"),
            "image_size": 224,
            "vision_width": 64,
            "num_keypoints": 32,
            "vision_out_dim": 64,
            "dim": 120,
            "n_heads": 6,
            "n_layers": 6,
            "dropout": 0.1,
            "offset_loss_scale": 1000.0,
        },
    }

    name: str = "bet"
    window: int = 2
    n_bins: int = 16
    image_size: int = 64
    vision_width: int = 16
    share_vision: bool = False
    num_keypoints: int = 16
    vision_out_dim: int = 32
    dim: int = 64
    n_heads: int = 4
    n_layers: int = 2
    ffn_ratio: float = 4.0
    dropout: float = 0.0
    focal_gamma: float = 2.0
    offset_loss_scale: float = 100.0
    temperature: float = 1.0
    kmeans_iters: int = 50
    kmeans_seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_vision_fields()
        self._check_width("dim", "n_heads", even=False)
        for f in ("window", "n_bins", "num_keypoints", "vision_out_dim", "n_layers", "kmeans_iters"):
            self._check_int(f, minimum=1)
        self._check_int("kmeans_seed", minimum=0)
        self._check_float("ffn_ratio", minimum=1e-3)
        self._check_float("dropout", minimum=0.0, maximum=0.99)
        self._check_float("focal_gamma", minimum=0.0)
        self._check_float("offset_loss_scale", minimum=0.0)
        self._check_float("temperature", minimum=0.0)


__all__ += ["ACTConfig", "BeTConfig", "DiffusionConfig", "FlowDiTConfig"]
