"""Semantic encoder: a small ViT trained by DINO self-distillation (Being-M0.7's latent space).

**Stands in for** the frozen DINO encoder of Being-M0.7 (§3.3, "Latent Visual
Representation": all frames are encoded by a DINO encoder, ``Z = E(V)``, and these
latents are both the inputs and the generation targets of the video stream; the action
expert encodes the current egocentric image with the same frozen encoder). The paper
uses a pretrained DINO; here a ViT-tiny-shaped model is trained on the simulator's frame
corpus (``wamlab.encoders.frames``) with the DINO recipe (Caron et al., 2021):

* **student / teacher**: the same ViT + projection head; the teacher gets no gradients
  and is an exponential moving average of the student,
  ``theta_t <- m * theta_t + (1 - m) * theta_s`` after every optimiser step, with ``m``
  following a cosine schedule from ``ema_momentum`` (0.996) to ``ema_momentum_end`` (1.0)
  over training (:func:`ema_momentum`, :meth:`DinoObjective.update_teacher`);
* **multi-crop**: ``global_crops`` (2) random resized crops of scale ``global_scale`` at
  ``image_size`` and ``local_crops`` smaller ones of scale ``local_scale`` at
  ``local_size``; colour jitter (brightness, contrast, saturation, hue, applied with
  probability ``jitter_p`` in that fixed order), random grayscale, horizontal flips --
  all in torch, on batches (:func:`multi_crop`). The teacher sees the global crops only,
  the student all crops (positional embeddings are interpolated to the crop's grid);
* **centering + sharpening**: teacher logits are centred by ``c`` and divided by the
  teacher temperature (``teacher_temp`` 0.04 after a linear warm-up from
  ``warmup_teacher_temp``), student logits by ``student_temp`` (0.1); ``c`` is an EMA of
  the teacher's batch-mean output, ``c <- center_momentum * c + (1 - center_momentum) *
  mean(teacher logits)`` (:meth:`DinoLoss.update_center`);
* **loss**: cross-entropy ``-sum_k P_t(k) log P_s(k)`` between the teacher's distribution
  of each global crop and the student's of every *other* crop, averaged over the pairs
  and the batch (:class:`DinoLoss`);
* head: 3-layer MLP -> L2-normalised bottleneck -> weight-normalised linear layer (unit
  norm rows, DINO's ``norm_last_layer``) to ``out_dim`` prototypes; the last layer is
  frozen for the first ``freeze_last_layer_steps`` steps, as in DINO (it gets no
  gradient, so the gradient norm that is clipped leaves it out).

Training runs through the one training loop, :func:`wamlab.train.train`, which drives
:class:`DinoObjective` (see :mod:`wamlab.encoders.objective`): AdamW on the student (no
weight decay on biases, norms and the positional embeddings), linear warm-up over
``warmup_frac * steps`` steps, then cosine from ``lr`` to ``min_lr`` at step ``steps``,
gradient clipping at ``grad_clip``, shuffled epochs over the frames; the teacher, center
and schedule updates run in the objective's ``after_step`` hook.

Left out of the DINO recipe: Gaussian blur and solarisation (64-px frames), the
weight-decay schedule (constant ``weight_decay``), and DINO's per-epoch schedules (here
per step). :meth:`DinoObjective.init_center` optionally starts the center at the teacher's
mean output instead of zeros.

**Limits of the cpu preset.** A few hundred steps at batch 32 on ~3.6k sim frames is
far from DINO's regime. The loss falls and the teacher does not collapse, but the
features mostly encode each frame's colour scheme (the per-seed object / background /
lighting draw). On held-out seeds, a 1-nearest-neighbour task probe
(:meth:`DinoObjective.finalize`) scores below chance with the CLS token. The patch tokens
keep the scene layout about as well as raw pixels do. DINO's full colour jitter would
remove the colour shortcut, but at this scale it made the teacher collapse to a
near-uniform output, so the cpu preset uses milder crops and jitter. For semantic
features, train the paper preset on a GPU or plug in real DINOv2 weights.

**Outputs** (the frozen *teacher* backbone, as DINO evaluates it): for images ``[B, 3,
H, W]`` (uint8 or float in [0, 1], any size, resized to ``image_size``; extra leading
dims are kept) ``SemanticEncoder(images) -> tokens [B, 1 + N, D]`` with the CLS token first
and ``N = (image_size / patch_size)**2`` patch tokens (row-major), after the final
LayerNorm. ``encode(images) -> {"cls": [B, D], "patches": [B, N, D]}``. cpu preset: D =
96, N = 64 (8x8 grid of 8-px patches); paper preset: ViT-S/14 at 224 px (D = 384, N = 256).

**Plugging in the real encoder**: ``wamlab.encoders.registry.get_encoder("semantic",
weights=PATH)`` (or ``$WAMLAB_SEMANTIC_WEIGHTS``). A Hugging Face DINOv2 folder
(``config.json`` with ``model_type: dinov2`` + weights, e.g. facebook/dinov2-small that
you downloaded yourself) is loaded with ``transformers`` from local files only and
wrapped by :class:`HFDinoV2Encoder`, which has the same interface (ImageNet-normalised,
resized to 224 px, tokens ``[B, 1 + 256, 384]`` for ViT-S/14). Nothing is ever downloaded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from wamlab.encoders.frames import FrameCorpus, to_float_images
from wamlab.encoders.objective import EncoderObjective, config_to_dict
from wamlab.nn.embed import sinusoidal_positions_2d
from wamlab.nn.transformer import TransformerBlock

__all__ = [
    "PRESETS",
    "VERSION",
    "DinoHead",
    "DinoLoss",
    "DinoObjective",
    "HFDinoV2Encoder",
    "SemanticConfig",
    "SemanticEncoder",
    "color_jitter",
    "ema_momentum",
    "multi_crop",
    "random_resized_crop",
]

VERSION = "1"
"""Part of the registry's cache key: bump when the model or training code changes."""

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class SemanticConfig:
    """ViT + DINO training hyper-parameters (defaults: the paper-sized ViT-S/14 at 224 px)."""

    # backbone
    image_size: int = 224
    patch_size: int = 14
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    ffn_ratio: float = 4.0
    # DINO head
    head_hidden: int = 2048
    head_bottleneck: int = 256
    out_dim: int = 65536
    # multi-crop and augmentation
    global_crops: int = 2
    global_scale: tuple[float, float] = (0.4, 1.0)
    local_crops: int = 6
    local_size: int = 98
    local_scale: tuple[float, float] = (0.05, 0.4)
    flip_p: float = 0.5
    jitter_p: float = 0.8
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1
    grayscale_p: float = 0.2
    # loss
    student_temp: float = 0.1
    teacher_temp: float = 0.04
    warmup_teacher_temp: float = 0.04
    teacher_temp_warmup_frac: float = 0.3
    center_momentum: float = 0.9
    ema_momentum: float = 0.996
    ema_momentum_end: float = 1.0
    # optimisation
    steps: int = 100_000
    batch_size: int = 256
    lr: float = 5e-4
    min_lr: float = 1e-6
    warmup_frac: float = 0.1
    weight_decay: float = 0.04
    grad_clip: float = 3.0
    freeze_last_layer_steps: int = 1000
    seed: int = 0

    def __post_init__(self):
        if self.image_size % self.patch_size or self.local_size % self.patch_size:
            raise ValueError(
                f"SemanticConfig: image_size {self.image_size} and local_size {self.local_size} "
                f"must be multiples of patch_size {self.patch_size}"
            )
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"SemanticConfig: embed_dim {self.embed_dim} must divide by num_heads {self.num_heads}"
            )
        if self.global_crops < 1:
            raise ValueError("SemanticConfig: global_crops must be >= 1")
        if self.global_crops + self.local_crops < 2:
            raise ValueError("SemanticConfig: DINO needs at least two crops per image")

    def to_dict(self) -> dict:
        """JSON-able fields (tuples as lists), as training checkpoints record them."""
        return config_to_dict(self)


PRESETS: dict[str, SemanticConfig] = {
    "paper": SemanticConfig(),
    # ~0.9M-parameter ViT at 64 px: 8x8 patches of 8 px; trains in ~4 min on 2 busy cores
    # ~0.35M-parameter ViT at 64 px (8x8 patches of 8 px), ~5 min on 2 busy cores. Milder
    # crops and colour jitter than DINO's: with DINO's own at this scale (batch 32, a few
    # hundred steps) the teacher collapsed to a near-uniform distribution.
    "cpu": SemanticConfig(
        image_size=64, patch_size=8, embed_dim=96, depth=3, num_heads=3, head_hidden=256,
        head_bottleneck=64, out_dim=512, global_scale=(0.5, 1.0), local_crops=2, local_size=32,
        local_scale=(0.2, 0.5), brightness=0.2, contrast=0.2, saturation=0.1, hue=0.03,
        grayscale_p=0.0, steps=400, batch_size=32, lr=1e-3, ema_momentum=0.99,
        freeze_last_layer_steps=20,
    ),
    "test": SemanticConfig(
        image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2, ffn_ratio=2.0,
        head_hidden=64, head_bottleneck=32, out_dim=64, local_crops=2, local_size=16, steps=4,
        batch_size=4, lr=1e-3, warmup_frac=0.0, freeze_last_layer_steps=0,
    ),
}  # fmt: skip


# ----------------------------------------------------------------------------- backbone


class SemanticEncoder(nn.Module):
    """ViT: patch embedding + CLS + learnable positions + pre-norm blocks + final LayerNorm.

    ``forward(images) -> [..., 1 + N, D]`` (CLS first); see the module docstring.
    """

    def __init__(self, config: SemanticConfig):
        super().__init__()
        self.config = config
        c = config
        self.image_size, self.patch_size, self.embed_dim = c.image_size, c.patch_size, c.embed_dim
        self.grid_size = c.image_size // c.patch_size
        self.num_patches = self.grid_size**2
        self.num_tokens = 1 + self.num_patches
        self.patch_embed = nn.Conv2d(3, c.embed_dim, c.patch_size, stride=c.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.embed_dim))
        pos = sinusoidal_positions_2d(self.grid_size, self.grid_size, c.embed_dim) * 0.02
        self.pos_embed = nn.Parameter(torch.cat([torch.zeros(1, c.embed_dim), pos])[None])
        self.blocks = nn.ModuleList(
            TransformerBlock(c.embed_dim, c.num_heads, c.ffn_ratio, qkv_bias=True)
            for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(c.embed_dim, eps=1e-6)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        self.apply(_init_vit)

    def _pos(self, gh: int, gw: int) -> Tensor:
        """Positional embeddings for a ``gh x gw`` patch grid (bicubic interpolation, as DINO)."""
        if (gh, gw) == (self.grid_size, self.grid_size):
            return self.pos_embed
        g, d = self.grid_size, self.embed_dim
        patch = self.pos_embed[:, 1:].reshape(1, g, g, d).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(gh, gw), mode="bicubic", align_corners=False)
        return torch.cat([self.pos_embed[:, :1], patch.flatten(2).transpose(1, 2)], dim=1)

    def forward_normalized(self, x: Tensor) -> Tensor:
        """ImageNet-normalised float images ``[B, 3, H, W]`` (H, W multiples of the patch,
        any size: crops of any scale) -> tokens ``[B, 1 + h*w, D]``."""
        p = self.patch_embed(x)  # [B, D, h, w]
        b, _, gh, gw = p.shape
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), p.flatten(2).transpose(1, 2)], dim=1)
        tokens = tokens + self._pos(gh, gw)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)

    def normalize(self, x: Tensor) -> Tensor:
        """Float images in [0, 1] -> ImageNet-normalised."""
        return (x - self.mean) / self.std

    def forward(self, images: Tensor) -> Tensor:
        x, lead = to_float_images(images, self.image_size)
        out = self.forward_normalized(self.normalize(x))
        return out.reshape(*lead, *out.shape[1:])

    def encode(self, images: Tensor) -> dict[str, Tensor]:
        """``{"cls": [..., D], "patches": [..., N, D]}``."""
        t = self(images)
        return {"cls": t[..., 0, :], "patches": t[..., 1:, :]}


def _init_vit(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


class DinoHead(nn.Module):
    """MLP (3 layers, GELU) -> L2-normalised bottleneck -> unit-norm-row linear to ``out_dim``."""

    def __init__(self, dim: int, hidden: int, bottleneck: int, out_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
            nn.Linear(hidden, bottleneck),
        )  # fmt: skip
        self.apply(_init_vit)
        self.last = nn.Parameter(torch.empty(out_dim, bottleneck))
        nn.init.trunc_normal_(self.last, std=0.02)

    def forward(self, x: Tensor, freeze_last: bool = False) -> Tensor:
        """Logits ``[B, out_dim]``; ``freeze_last``: no gradient flows into the last layer."""
        z = F.normalize(self.mlp(x), dim=-1, eps=1e-6)
        last = self.last.detach() if freeze_last else self.last
        return F.linear(z, F.normalize(last, dim=-1))


class _DinoNet(nn.Module):
    """Backbone + head on the CLS token of a list of crops (one forward per resolution)."""

    def __init__(self, config: SemanticConfig):
        super().__init__()
        c = config
        self.backbone = SemanticEncoder(c)
        self.head = DinoHead(c.embed_dim, c.head_hidden, c.head_bottleneck, c.out_dim)

    def forward(self, crops: list[Tensor], freeze_last: bool = False) -> Tensor:
        """Normalised crops (same-size crops batched together) -> logits ``[len(crops) * B, K]``
        (``freeze_last``: see :meth:`DinoHead.forward`)."""
        outs, i = [], 0
        while i < len(crops):
            j = i
            while j < len(crops) and crops[j].shape == crops[i].shape:
                j += 1
            cls = self.backbone.forward_normalized(torch.cat(crops[i:j]))[:, 0]
            outs.append(self.head(cls, freeze_last))
            i = j
        return torch.cat(outs)


# ----------------------------------------------------------------------------- augmentation


def _uniform(n: int, lo: float, hi: float, gen: torch.Generator | None, device) -> Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=gen, device="cpu").to(device)


def random_resized_crop(
    x: Tensor,
    size: int,
    scale: tuple[float, float],
    gen: torch.Generator | None = None,
    ratio: tuple[float, float] = (3 / 4, 4 / 3),
    flip_p: float = 0.5,
) -> Tensor:
    """Per-sample random resized crops (area fraction in ``scale``, aspect ratio in
    ``ratio`` log-uniform, random position) resampled bilinearly to ``size``, each
    flipped horizontally with probability ``flip_p``. ``x [B, C, H, W] -> [B, C, size, size]``.
    Random numbers come from ``gen`` (a CPU generator; None: torch's global RNG), so crops
    are reproducible."""
    b, dev = x.shape[0], x.device
    area = _uniform(b, scale[0], scale[1], gen, dev)
    log_r = _uniform(b, math.log(ratio[0]), math.log(ratio[1]), gen, dev)
    r = torch.exp(log_r)
    w = torch.sqrt(area * r).clamp(max=1.0)  # crop width / image width
    h = torch.sqrt(area / r).clamp(max=1.0)
    cx = (2 * _uniform(b, 0, 1, gen, dev) - 1) * (1 - w)  # centre in [-1, 1] coordinates
    cy = (2 * _uniform(b, 0, 1, gen, dev) - 1) * (1 - h)
    flip = torch.where(_uniform(b, 0, 1, gen, dev) < flip_p, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3, device=dev, dtype=x.dtype)
    theta[:, 0, 0] = w * flip
    theta[:, 0, 2] = cx
    theta[:, 1, 1] = h
    theta[:, 1, 2] = cy
    grid = F.affine_grid(theta, [b, x.shape[1], size, size], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)


def _gray(x: Tensor) -> Tensor:
    return 0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]


def _rotate_hue(x: Tensor, angle: Tensor) -> Tensor:
    """Rotate the chroma of RGB images by ``angle [B]`` radians in YIQ space."""
    to_yiq = x.new_tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    from_yiq = torch.linalg.inv(to_yiq)
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    rot = torch.stack(
        [
            torch.stack([one, zero, zero], -1),
            torch.stack([zero, c, -s], -1),
            torch.stack([zero, s, c], -1),
        ],
        -2,
    )  # fmt: skip  [B, 3, 3]
    m = from_yiq @ rot @ to_yiq  # [B, 3, 3]
    return torch.einsum("bij,bjhw->bihw", m, x)


def color_jitter(
    x: Tensor,
    gen: torch.Generator | None = None,
    p: float = 0.8,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.2,
    hue: float = 0.1,
    grayscale_p: float = 0.2,
) -> Tensor:
    """Colour jitter on float images in [0, 1] ``[B, 3, H, W]``: with probability ``p``,
    brightness (scale by U(1-b, 1+b)), contrast (blend with the mean grey), saturation
    (blend with the greyscale image), hue (chroma rotation by U(-h, h) turns), in this
    order; then greyscale with probability ``grayscale_p``; clamped to [0, 1]. Random
    numbers come from ``gen`` (None: torch's global RNG)."""
    b, dev = x.shape[0], x.device
    view = (b, 1, 1, 1)
    on = (_uniform(b, 0, 1, gen, dev) < p).to(x.dtype)
    bf = 1 + on * _uniform(b, -brightness, brightness, gen, dev)
    cf = 1 + on * _uniform(b, -contrast, contrast, gen, dev)
    sf = 1 + on * _uniform(b, -saturation, saturation, gen, dev)
    hf = on * _uniform(b, -hue, hue, gen, dev) * 2 * math.pi
    x = (x * bf.view(view)).clamp(0, 1)
    m = _gray(x).mean(dim=(1, 2, 3), keepdim=True)
    x = ((x - m) * cf.view(view) + m).clamp(0, 1)
    g = _gray(x)
    x = ((x - g) * sf.view(view) + g).clamp(0, 1)
    x = _rotate_hue(x, hf).clamp(0, 1)
    gs = (_uniform(b, 0, 1, gen, dev) < grayscale_p).view(view)
    return torch.where(gs, _gray(x).expand_as(x), x)


def multi_crop(x: Tensor, config: SemanticConfig, gen: torch.Generator | None = None) -> list[Tensor]:
    """Float images in [0, 1] ``[B, 3, H, W]`` -> ``global_crops`` crops ``[B, 3, S, S]``
    followed by ``local_crops`` crops ``[B, 3, s, s]`` (S = image_size, s = local_size),
    each independently cropped, flipped and colour-jittered (not yet normalised); random
    numbers from ``gen`` (None: torch's global RNG)."""
    c = config
    out = []
    for i in range(c.global_crops + c.local_crops):
        size, scale = (
            (c.image_size, c.global_scale) if i < c.global_crops else (c.local_size, c.local_scale)
        )
        v = random_resized_crop(x, size, scale, gen, flip_p=c.flip_p)
        v = color_jitter(
            v, gen, c.jitter_p, c.brightness, c.contrast, c.saturation, c.hue, c.grayscale_p
        )
        out.append(v)
    return out


# ----------------------------------------------------------------------------- loss


class DinoLoss(nn.Module):
    """DINO cross-entropy with teacher centering and sharpening.

    ``forward(student [n_s * B, K], teacher [n_g * B, K], teacher_temp)`` returns the mean
    over pairs (global crop i of the teacher, crop j != i of the student) and the batch of
    ``-sum_k softmax((t_i - c) / teacher_temp)_k * log_softmax(s_j / student_temp)_k``.
    The center is **not** updated in ``forward``; call :meth:`update_center` with the
    teacher logits afterwards (DINO updates it after computing the loss).
    """

    def __init__(
        self, out_dim: int, n_global: int, student_temp: float = 0.1, center_momentum: float = 0.9
    ):
        super().__init__()
        self.n_global, self.student_temp, self.center_momentum = (
            n_global,
            student_temp,
            center_momentum,
        )
        self.register_buffer("center", torch.zeros(1, out_dim))

    def teacher_probs(self, teacher: Tensor, teacher_temp: float) -> Tensor:
        return F.softmax((teacher - self.center) / teacher_temp, dim=-1)

    def forward(self, student: Tensor, teacher: Tensor, teacher_temp: float) -> Tensor:
        n_s = student.shape[0] // (teacher.shape[0] // self.n_global)
        s_logp = F.log_softmax(student / self.student_temp, dim=-1).chunk(n_s)
        t_p = self.teacher_probs(teacher, teacher_temp).detach().chunk(self.n_global)
        total, terms = student.new_zeros(()), 0
        for i, q in enumerate(t_p):
            for j, lp in enumerate(s_logp):
                if j == i:
                    continue
                total = total + (-q * lp).sum(-1).mean()
                terms += 1
        return total / terms

    @torch.no_grad()
    def update_center(self, teacher: Tensor) -> None:
        """``c <- m * c + (1 - m) * mean over the batch of teacher logits``."""
        batch_center = teacher.mean(dim=0, keepdim=True)
        self.center.mul_(self.center_momentum).add_(batch_center * (1 - self.center_momentum))


# ----------------------------------------------------------------------------- schedules


def _cosine(step: int, total: int, start: float, end: float) -> float:
    if total <= 1:
        return end
    t = min(max(step, 0), total - 1) / (total - 1)
    return end + (start - end) * 0.5 * (1 + math.cos(math.pi * t))


def ema_momentum(step: int, total: int, start: float = 0.996, end: float = 1.0) -> float:
    """Teacher EMA momentum at optimiser step ``step`` (0-based): cosine from ``start`` at
    step 0 to ``end`` at step ``total - 1`` (DINO's schedule, per step)."""
    return _cosine(step, total, start, end)


def _teacher_temp(step: int, c: SemanticConfig) -> float:
    warm = int(c.teacher_temp_warmup_frac * c.steps)
    if step >= warm:
        return c.teacher_temp
    return c.warmup_teacher_temp + (c.teacher_temp - c.warmup_teacher_temp) * step / warm


# ----------------------------------------------------------------------------- objective


class DinoObjective(EncoderObjective):
    """DINO as a module for :func:`wamlab.train.train`: student, EMA teacher, center.

    ``forward(batch)`` takes ``batch["images"]`` (uint8 / float ``[B, 3, H, W]``), makes
    the crops (torch's global RNG) and returns the DINO loss of the student against the
    teacher at this step's teacher temperature; the last layer of the student's head gets
    no gradient during the first ``freeze_last_layer_steps`` steps. ``after_step(step)``
    moves the teacher towards the student (:meth:`update_teacher`, momentum
    :func:`ema_momentum` of the step just taken), updates the center with the teacher
    logits of that step's forward (:meth:`DinoLoss.update_center`) and counts the step
    in the buffer ``steps_done``, which the schedules read (a checkpoint holds it with
    the weights). The loop optimises the student only: the teacher has no gradients. No
    weight decay on the positional embeddings. ``encoder`` is the teacher backbone (what
    the registry exports). The center is the batch mean of one process: train it with one
    process (DINO all-reduces it across processes).
    """

    name = "semantic"

    def __init__(self, config: SemanticConfig):
        super().__init__(config)
        c = config
        with torch.random.fork_rng(devices=[]):  # reproducible init, caller's RNG untouched
            torch.manual_seed(c.seed)
            self.student = _DinoNet(c)
            self.teacher = _DinoNet(c)
        self.teacher.load_state_dict(self.student.state_dict())
        self.teacher.requires_grad_(False)
        self.loss_fn = DinoLoss(c.out_dim, c.global_crops, c.student_temp, c.center_momentum)
        self.register_buffer("steps_done", torch.zeros((), dtype=torch.long))
        self._teacher_logits: Tensor | None = None  # of the last training forward, for the center

    @property
    def encoder(self) -> SemanticEncoder:
        return self.teacher.backbone

    def warmup_steps(self) -> int:
        """``warmup_frac`` of ``steps``."""
        return int(self.config.warmup_frac * self.config.steps)

    def no_weight_decay(self) -> list[str]:
        return [f"student.{n}" for n, _ in self.student.named_parameters() if "pos_embed" in n]

    @staticmethod
    def corpus_tensors(corpus: FrameCorpus, config: SemanticConfig) -> dict[str, Tensor]:
        """All RGB frames of the corpus (every camera), with task and camera labels."""
        return {
            "images": corpus.image_tensor(),
            "task": torch.from_numpy(corpus.task.astype("int64")),
            "camera": torch.from_numpy(corpus.camera.astype("int64")),
        }

    @torch.no_grad()
    def init_center(self, images: Tensor) -> None:
        """Set the center to the teacher's mean logits over global crops of ``images``
        (uint8 / float ``[N, 3, H, W]``) instead of DINO's zeros: skips the start-up
        transient during which the center catches up (an option; the presets keep zeros).
        The crops draw from torch's global RNG."""
        x, _ = to_float_images(images.to(self.device))
        crops = [self.student.backbone.normalize(v) for v in multi_crop(x, self.config)]
        self.loss_fn.center.copy_(
            self.teacher(crops[: self.config.global_crops]).mean(0, keepdim=True)
        )

    @torch.no_grad()
    def update_teacher(self, momentum: float) -> None:
        """``theta_t <- momentum * theta_t + (1 - momentum) * theta_s`` for every parameter."""
        for pt, ps in zip(self.teacher.parameters(), self.student.parameters(), strict=True):
            pt.mul_(momentum).add_(ps.detach() * (1 - momentum))

    def losses(self, images: Tensor, step: int) -> tuple[Tensor, Tensor, dict[str, float]]:
        """Crops -> (loss, teacher logits, metrics) for a float batch in [0, 1] at 0-based
        step ``step`` (no update)."""
        c = self.config
        crops = [self.student.backbone.normalize(v) for v in multi_crop(images, c)]
        with torch.no_grad():
            t_out = self.teacher(crops[: c.global_crops])
        s_out = self.student(crops, freeze_last=step < c.freeze_last_layer_steps)
        temp = _teacher_temp(step, c)
        loss = self.loss_fn(s_out, t_out, temp)
        with torch.no_grad():
            q = self.loss_fn.teacher_probs(t_out, temp)
            entropy = -(q * q.clamp_min(1e-12).log()).sum(-1).mean().item()
        return loss, t_out, {"teacher_entropy": entropy, "teacher_temp": temp}

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        c = self.config
        step = int(self.steps_done)
        x, _ = to_float_images(batch["images"])
        loss, t_out, metrics = self.losses(x, step)
        if self.training:
            self._teacher_logits = t_out
        momentum = ema_momentum(step, c.steps, c.ema_momentum, c.ema_momentum_end)
        return loss, {"loss": loss.item(), "teacher_momentum": momentum, **metrics}

    @torch.no_grad()
    def after_step(self, step: int) -> None:
        """The teacher and center updates of optimizer step ``step`` (1-based), see the class."""
        c = self.config
        self.update_teacher(ema_momentum(step - 1, c.steps, c.ema_momentum, c.ema_momentum_end))
        if self._teacher_logits is not None:
            self.loss_fn.update_center(self._teacher_logits)
            self._teacher_logits = None
        self.steps_done.fill_(step)

    @torch.no_grad()
    def features(self, images: Tensor, batch: int = 256) -> tuple[Tensor, Tensor]:
        """Teacher features of uint8 / float images, each L2-normalised: CLS ``[N, D]`` and
        the flattened patch tokens ``[N, N_p * D]``."""
        enc = self.encoder.eval()
        cls, patches = [], []
        for i in range(0, len(images), batch):
            t = enc(images[i : i + batch].to(self.device))
            cls.append(t[:, 0])
            patches.append(t[:, 1:].flatten(1))
        return F.normalize(torch.cat(cls), dim=-1), F.normalize(torch.cat(patches), dim=-1)

    @torch.no_grad()
    def finalize(
        self,
        data: dict[str, Tensor],
        eval_data: dict[str, Tensor] | None = None,
        max_images: int = 2048,
    ) -> dict[str, float]:
        """Sanity metrics of the teacher features: ``feature_std`` (mean per-dimension std
        of the normalised CLS features; ~0 means collapse) and, with ``eval_data`` and task
        labels, 1-nearest-neighbour (cosine) task accuracy of held-out frames against the
        training frames of the same camera, with the CLS token (``eval_knn_task_acc``), the
        flattened patch tokens (``..._patches``) and raw 8x8 pixels (``..._pixels``)."""

        def sub(d):
            n = d["images"].shape[0]
            return torch.linspace(0, n - 1, min(n, max_images)).long()

        i_tr = sub(data)
        cls_tr, pat_tr = self.features(data["images"][i_tr])
        out = {"feature_std": cls_tr.std(0).mean().item()}
        if eval_data is None or "task" not in data or eval_data["images"].shape[0] == 0:
            return out
        i_ev = sub(eval_data)
        cls_ev, pat_ev = self.features(eval_data["images"][i_ev])
        y_tr, y_ev = data["task"][i_tr], eval_data["task"][i_ev]
        c_tr, c_ev = data["camera"][i_tr], eval_data["camera"][i_ev]
        same_cam = (c_ev[:, None] == c_tr[None, :]).to(self.device)

        def knn(a, b):  # neighbours among training frames of the same camera
            sim = (b @ a.T).masked_fill(~same_cam, -2.0)
            return (y_tr[sim.argmax(1).cpu()] == y_ev).float().mean().item()

        def pixels(im):
            x, _ = to_float_images(im, 8)
            return F.normalize(x.flatten(1) - 0.5, dim=-1).to(self.device)

        out["eval_knn_task_acc"] = knn(cls_tr, cls_ev)
        out["eval_knn_task_acc_patches"] = knn(pat_tr, pat_ev)
        out["eval_knn_task_acc_pixels"] = knn(
            pixels(data["images"][i_tr]), pixels(eval_data["images"][i_ev])
        )
        return out


# ----------------------------------------------------------------------------- real DINOv2


class HFDinoV2Encoder(nn.Module):
    """A Hugging Face ``Dinov2Model`` behind :class:`SemanticEncoder`'s interface.

    ``HFDinoV2Encoder.from_local(path)`` loads ``path`` (a folder with ``config.json`` and
    weights) with ``local_files_only=True``. Images are resized to ``image_size`` (224 by
    default, a multiple of the model's patch size), ImageNet-normalised, and the last
    hidden state (after the final LayerNorm: CLS, then the patch tokens) is returned as
    ``[..., 1 + N, D]``. Register tokens of DINOv2-with-registers variants are dropped.
    """

    def __init__(self, model: nn.Module, image_size: int = 224):
        super().__init__()
        self.model = model
        cfg = model.config
        self.patch_size = int(cfg.patch_size)
        if image_size % self.patch_size:
            raise ValueError(
                f"image_size {image_size} must be a multiple of the patch size {self.patch_size}"
            )
        self.image_size = image_size
        self.embed_dim = int(cfg.hidden_size)
        self.grid_size = image_size // self.patch_size
        self.num_patches = self.grid_size**2
        self.num_tokens = 1 + self.num_patches
        self.num_registers = int(getattr(cfg, "num_register_tokens", 0) or 0)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_local(cls, path, image_size: int = 224) -> HFDinoV2Encoder:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        # lazy: transformers only for a local checkpoint, after HF_HUB_OFFLINE is set
        from transformers import AutoModel

        return cls(AutoModel.from_pretrained(str(path), local_files_only=True), image_size)

    def forward(self, images: Tensor) -> Tensor:
        x, lead = to_float_images(images, self.image_size)
        h = self.model(pixel_values=(x - self.mean) / self.std).last_hidden_state
        h = torch.cat([h[:, :1], h[:, 1 + self.num_registers :]], dim=1)
        return h.reshape(*lead, *h.shape[1:])

    def encode(self, images: Tensor) -> dict[str, Tensor]:
        t = self(images)
        return {"cls": t[..., 0, :], "patches": t[..., 1:, :]}
