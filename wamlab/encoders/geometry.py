"""Geometry encoder: a small ViT whose R register tokens are trained to carry depth.

**Stands in for** VGGT-Omega in LaST 1.0 (§III-D.1, "Geometry-Aware Future Targets"): a
frozen geometry foundation model encodes the *future wrist frames* of each arm, and its
``R = 16`` register tokens per frame are the compact implicit geometric latents the
policy learns to predict (``Z = [Z_left, Z_right]``, ``16 x F`` tokens per arm); they are
used only as training targets. Here a ViT is trained on the wrist views of the
simulator's frame corpus (``wamlab.encoders.frames``) to predict metric depth.

Architecture (``GeometryEncoder``):

1. patch embedding (``patch_size`` px, learnable positions) of the image, plus
   ``num_registers`` learnable register tokens (each its own embedding, no position);
2. ``depth`` pre-norm transformer blocks over ``[registers; patches]`` (joint
   attention), final LayerNorm; the register outputs ``Z [R, D]`` are the latents;
3. two depth heads, both trained:

   * a **dense head** (as VGGT's depth head reads the patch tokens): a linear layer maps
     each output patch token to the ``patch_size**2`` log-depths of its patch;
   * a **register decoder** that sees **only the registers**: one learnable query per
     patch position runs ``decoder_depth`` blocks of self-attention + cross-attention to
     ``Z``, then a linear layer to the log-depths of its patch.

Because the register decoder's depth map has to pass through the R registers (a
bottleneck of R x D numbers), the registers are geometry latents by construction -- the
role VGGT-Omega's registers play for LaST; the dense head gives the backbone a direct
per-patch depth signal, so geometric features (which the registers read through
attention) form faster. Loss per head: L1 on log depth, depth clipped to ``[min_depth,
max_depth]`` (far background reads ``max_depth``), plus ``grad_weight`` x L1 of the
error's neighbouring differences; total = ``dense_weight`` x dense + ``register_weight``
x register.

**Outputs**: ``GeometryEncoder(images [..., 3, H, W]) -> registers [..., R, D]`` (uint8
or float in [0, 1], resized to ``image_size``); ``predict_depth(images, source="dense" |
"registers") -> [..., S, S]`` metres; ``point_map(images, K, source) -> [..., S, S, 3]``
camera-frame (OpenCV) 3-D points from the predicted depth and intrinsics ``K [3, 3]``
(``wamlab.sim.camera`` conventions; the wrist cameras' K from the corpus is stored as
buffer ``default_K``). cpu preset: R = 16, D = 96; paper preset: R = 16, D = 384.
Frames are encoded independently (VGGT-Omega fuses the F future frames of a sequence
jointly): encode ``[B, F, 3, H, W]`` to get ``[B, F, R, D]``, then flatten to LaST's
``R * F`` tokens per arm.

At the cpu scale the register path is clearly weaker than the dense head (see the
``eval_*_registers`` metrics that ``GeometryObjective.finalize`` saves with the checkpoint).

**Training** runs through the one training loop, :func:`wamlab.train.train`, which drives
:class:`GeometryObjective` (see :mod:`wamlab.encoders.objective`): AdamW (weight decay
``weight_decay``, none on biases, norms, positional embeddings, decoder queries and
registers), linear warm-up over ``warmup_steps``, then cosine from ``lr`` to ``min_lr`` at
step ``steps``, gradient clipping at ``grad_clip``, shuffled epochs over the pairs.

**Plugging in the real VGGT-Omega**: ``wamlab.encoders.registry.register_weights_loader(
"geometry", loader)`` with ``loader(path, device) -> module`` whose ``forward(images)``
returns the register tokens ``[..., R, D]`` (and ``num_registers`` / ``embed_dim``
attributes), then ``get_encoder("geometry", weights=path)`` or
``$WAMLAB_GEOMETRY_WEIGHTS``. Nothing is ever downloaded.
"""

from __future__ import annotations

import math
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
    "GeometryConfig",
    "GeometryEncoder",
    "GeometryObjective",
    "depth_loss",
]

VERSION = "2"
"""Part of the registry's cache key: bump when the model or training code changes."""


@dataclass(frozen=True)
class GeometryConfig:
    """Register ViT + depth decoder + training hyper-parameters (defaults: paper-sized)."""

    image_size: int = 224
    patch_size: int = 14
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    ffn_ratio: float = 4.0
    num_registers: int = 16  # LaST: R = 16 registers per frame
    decoder_depth: int = 4
    min_depth: float = 0.02
    max_depth: float = 3.0
    grad_weight: float = 0.5
    dense_weight: float = 1.0
    register_weight: float = 1.0
    cameras: tuple[str, ...] = ("wrist_left", "wrist_right")
    # horizontal flips of image and depth (geometrically valid, but they swap the sides on
    # which the wrist cameras see their own hand; off by default)
    flip_p: float = 0.0
    steps: int = 100_000
    batch_size: int = 64
    lr: float = 3e-4
    min_lr: float = 1e-6
    warmup_steps: int = 1000
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(
                f"GeometryConfig: image_size {self.image_size} must divide by patch_size {self.patch_size}"
            )
        if self.num_registers < 1:
            raise ValueError("GeometryConfig: num_registers must be >= 1")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError("GeometryConfig: need 0 < min_depth < max_depth")

    def to_dict(self) -> dict:
        """JSON-able fields (tuples as lists), as training checkpoints record them."""
        return config_to_dict(self)


PRESETS: dict[str, GeometryConfig] = {
    "paper": GeometryConfig(),
    # ~0.5M parameters, R = 16 registers of D = 96; ~4 min on 2 busy cores
    "cpu": GeometryConfig(
        image_size=64, patch_size=8, embed_dim=96, depth=3, num_heads=3, decoder_depth=1,
        steps=600, batch_size=32, lr=1e-3, min_lr=2e-5, warmup_steps=30,
    ),
    "test": GeometryConfig(
        image_size=32, patch_size=8, embed_dim=32, depth=1, num_heads=2, ffn_ratio=2.0,
        num_registers=4, decoder_depth=1, steps=3, batch_size=4, lr=2e-3, warmup_steps=0,
    ),
}  # fmt: skip


def _default_K(size: int) -> Tensor:
    f = (size / 2) / math.tan(math.radians(45.0) / 2)
    return torch.tensor([[f, 0.0, size / 2], [0.0, f, size / 2], [0.0, 0.0, 1.0]])


class GeometryEncoder(nn.Module):
    """Wrist image -> R register tokens (the geometry latents); depth decoded from them."""

    def __init__(self, config: GeometryConfig):
        super().__init__()
        self.config = c = config
        self.image_size, self.patch_size = c.image_size, c.patch_size
        self.embed_dim, self.num_registers = c.embed_dim, c.num_registers
        self.grid_size = c.image_size // c.patch_size
        self.num_patches = self.grid_size**2
        d = c.embed_dim
        self.patch_embed = nn.Conv2d(3, d, c.patch_size, stride=c.patch_size)
        pos = sinusoidal_positions_2d(self.grid_size, self.grid_size, d) * 0.02
        self.pos_embed = nn.Parameter(pos[None].clone())
        self.registers = nn.Parameter(torch.randn(1, c.num_registers, d) * 0.02)
        self.blocks = nn.ModuleList(
            TransformerBlock(d, c.num_heads, c.ffn_ratio, qkv_bias=True) for _ in range(c.depth)
        )
        self.norm = nn.LayerNorm(d, eps=1e-6)
        # decoder: per-patch queries attend to the registers only
        self.queries = nn.Parameter(pos[None].clone())
        self.dec_blocks = nn.ModuleList(
            TransformerBlock(d, c.num_heads, c.ffn_ratio, context_dim=d, qkv_bias=True)
            for _ in range(c.decoder_depth)
        )
        self.dec_norm = nn.LayerNorm(d, eps=1e-6)
        self.depth_head = nn.Linear(d, c.patch_size**2)
        self.dense_head = nn.Linear(d, c.patch_size**2)
        self.register_buffer("default_K", _default_K(c.image_size))
        self.apply(_init)
        for head in (self.depth_head, self.dense_head):  # start at the geometric mid depth
            nn.init.zeros_(head.weight)
            nn.init.constant_(head.bias, math.log(math.sqrt(c.min_depth * c.max_depth)))

    def encode_tokens(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Float images in [0, 1] ``[B, 3, S, S]`` -> (registers ``[B, R, D]``, patch tokens
        ``[B, N, D]``), after the final LayerNorm."""
        p = self.patch_embed(x * 2.0 - 1.0).flatten(2).transpose(1, 2) + self.pos_embed
        t = torch.cat([self.registers.expand(p.shape[0], -1, -1), p], dim=1)
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return t[:, : self.num_registers], t[:, self.num_registers :]

    def _unpatchify(self, out: Tensor) -> Tensor:  # [B, g*g, p*p] -> [B, S, S]
        b, g, p = out.shape[0], self.grid_size, self.patch_size
        return out.reshape(b, g, g, p, p).permute(0, 1, 3, 2, 4).reshape(b, g * p, g * p)

    def decode_log_depth(self, registers: Tensor) -> Tensor:
        """Registers ``[B, R, D]`` -> log depth ``[B, S, S]`` (log metres), registers only."""
        q = self.queries.expand(registers.shape[0], -1, -1)
        for blk in self.dec_blocks:
            q = blk(q, context=registers)
        return self._unpatchify(self.depth_head(self.dec_norm(q)))

    def dense_log_depth(self, patches: Tensor) -> Tensor:
        """Patch tokens ``[B, N, D]`` -> log depth ``[B, S, S]`` (the dense head)."""
        return self._unpatchify(self.dense_head(patches))

    def forward(self, images: Tensor) -> Tensor:
        x, lead = to_float_images(images, self.image_size)
        z, _ = self.encode_tokens(x)
        return z.reshape(*lead, *z.shape[1:])

    def predict_depth(self, images: Tensor, source: str = "dense") -> Tensor:
        """Metric depth ``[..., S, S]`` from the dense head (``source="dense"``) or decoded
        from the registers alone (``"registers"``), clipped to the trained range."""
        if source not in ("dense", "registers"):
            raise ValueError(f"source must be 'dense' or 'registers', got {source!r}")
        x, lead = to_float_images(images, self.image_size)
        c = self.config
        z, patches = self.encode_tokens(x)
        log_d = self.dense_log_depth(patches) if source == "dense" else self.decode_log_depth(z)
        d = log_d.exp().clamp(c.min_depth, c.max_depth)
        return d.reshape(*lead, *d.shape[1:])

    def point_map(self, images: Tensor, K: Tensor | None = None, source: str = "dense") -> Tensor:
        """Camera-frame points ``[..., S, S, 3]`` (OpenCV: x right, y down, z forward) of the
        predicted depth through pixel centres, with ``K [3, 3]`` (default: ``default_K``)."""
        depth = self.predict_depth(images, source)
        K = (
            self.default_K
            if K is None
            else torch.as_tensor(K, dtype=depth.dtype, device=depth.device)
        )
        s = self.image_size
        ij = torch.arange(s, device=depth.device, dtype=depth.dtype) + 0.5
        v, u = torch.meshgrid(ij, ij, indexing="ij")
        x = (u - K[0, 2]) / K[0, 0] * depth
        y = (v - K[1, 2]) / K[1, 1] * depth
        return torch.stack([x, y, depth], dim=-1)


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def depth_loss(
    pred_log: Tensor, target: Tensor, config: GeometryConfig
) -> tuple[Tensor, dict[str, float]]:
    """L1 on log depth + ``grad_weight`` x L1 of the log-depth gradients (target clipped
    to ``[min_depth, max_depth]``). ``pred_log [B, S, S]``, ``target [B, S, S]`` metres."""
    t = target.clamp(config.min_depth, config.max_depth).log()
    err = pred_log - t
    l1 = err.abs().mean()
    gx = (err[:, :, 1:] - err[:, :, :-1]).abs().mean()
    gy = (err[:, 1:, :] - err[:, :-1, :]).abs().mean()
    loss = l1 + config.grad_weight * (gx + gy)
    with torch.no_grad():
        rmse = (
            (pred_log.exp().clamp(config.min_depth, config.max_depth) - t.exp())
            .pow(2)
            .mean()
            .sqrt()
        )
    return loss, {"log_l1": l1.item(), "rmse_m": rmse.item()}


class GeometryObjective(EncoderObjective):
    """Trains a :class:`GeometryEncoder` on (wrist image, depth) pairs through
    :func:`wamlab.train.train` (``encoder``: the model to export).

    A sample is ``{"images": uint8 [3, H, W], "depth": float [H, W]}``. ``forward(batch)``
    flips each pair horizontally with probability ``flip_p`` (torch's global RNG) and
    minimises ``dense_weight`` x :func:`depth_loss` of the dense head +
    ``register_weight`` x that of the register decoder (metrics ``reg_*``). No weight
    decay on the positional embeddings, the decoder queries and the register tokens.
    """

    name = "geometry"
    sample_keys = ("images", "depth")

    def __init__(self, config: GeometryConfig):
        super().__init__(config)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.model = GeometryEncoder(config)

    @property
    def encoder(self) -> GeometryEncoder:
        return self.model

    def no_weight_decay(self) -> list[str]:
        return [f"model.{name}" for name in ("pos_embed", "queries", "registers")]

    @staticmethod
    def corpus_tensors(corpus: FrameCorpus, config: GeometryConfig) -> dict[str, Tensor]:
        """Frames of ``config.cameras`` (all frames if the corpus has none of them) + depth."""
        if corpus.depth is None:
            raise ValueError(
                "the geometry encoder needs a corpus with depth (FrameCorpusConfig(depth=True))"
            )
        cams = [c for c in config.cameras if c in corpus.cameras]
        idx = corpus.indices(cams) if cams else corpus.indices()
        data = {"images": corpus.image_tensor(idx), "depth": corpus.depth_tensor(idx)}
        if len(idx):
            # the intrinsics of the first selected frame (all wrist cameras share them)
            data["K"] = torch.from_numpy(corpus.K[idx[0]].astype("float32"))
        return data

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        c = self.config
        x, _ = to_float_images(batch["images"], c.image_size)
        d = batch["depth"].float()
        if d.shape[-1] != c.image_size:
            d = F.interpolate(d[:, None], size=(c.image_size, c.image_size), mode="nearest")[:, 0]
        flip = (torch.rand(x.shape[0]) < c.flip_p).to(x.device)
        x = torch.where(flip.view(-1, 1, 1, 1), x.flip(-1), x)
        d = torch.where(flip.view(-1, 1, 1), d.flip(-1), d)
        z, patches = self.model.encode_tokens(x)
        dense, m_dense = depth_loss(self.model.dense_log_depth(patches), d, c)
        reg, m_reg = depth_loss(self.model.decode_log_depth(z), d, c)
        loss = c.dense_weight * dense + c.register_weight * reg
        return loss, {"loss": loss.item(), **m_dense, **{f"reg_{k}": v for k, v in m_reg.items()}}

    def _clipped_depth(self, depth: Tensor) -> Tensor:
        c = self.config
        d = depth.to(self.device).float()
        if d.shape[-1] != c.image_size:
            d = F.interpolate(d[:, None], size=(c.image_size, c.image_size), mode="nearest")[:, 0]
        return d.clamp(c.min_depth, c.max_depth)

    @torch.no_grad()
    def evaluate(
        self, data: dict[str, Tensor], baseline_depth: Tensor | None = None, max_images: int = 1024
    ) -> dict[str, float]:
        """Depth metrics of the predictions on ``data`` (depth clipped to the trained range):
        ``log_l1`` (mean |log pred - log depth|, the training loss's main term),
        ``abs_rel`` (mean |pred - depth| / depth), ``delta1`` (share of pixels with
        max(pred / depth, depth / pred) < 1.25) and ``rmse_m`` of the dense head; the same
        with ``_registers`` for the depth decoded from the registers alone, and with
        ``_baseline`` for a model without vision that predicts, for every frame, the
        per-pixel median depth of ``baseline_depth`` (default: of ``data`` itself)."""
        m, c = self.model, self.config
        m.eval()
        n = data["images"].shape[0]
        idx = torch.linspace(0, n - 1, min(n, max_images)).long()
        x, _ = to_float_images(data["images"][idx].to(self.device), c.image_size)
        d = self._clipped_depth(data["depth"][idx])
        preds = {
            tag: torch.cat([m.predict_depth(x[i : i + 256], src) for i in range(0, len(x), 256)])
            for tag, src in (("", "dense"), ("_registers", "registers"))
        }
        ref = self._clipped_depth(data["depth"] if baseline_depth is None else baseline_depth)
        preds["_baseline"] = ref.median(dim=0, keepdim=True).values.expand_as(d)
        out = {}
        for tag, p in preds.items():
            ratio = torch.maximum(p / d, d / p)
            out[f"log_l1{tag}"] = (p.log() - d.log()).abs().mean().item()
            out[f"abs_rel{tag}"] = ((p - d).abs() / d).mean().item()
            out[f"delta1{tag}"] = (ratio < 1.25).float().mean().item()
            out[f"rmse_m{tag}"] = (p - d).pow(2).mean().sqrt().item()
        return out

    @torch.no_grad()
    def finalize(
        self, data: dict[str, Tensor], eval_data: dict[str, Tensor] | None = None
    ) -> dict[str, float]:
        """Store the corpus intrinsics as ``default_K``; report :meth:`evaluate` on
        ``eval_data`` (``eval_*``, baseline = per-pixel median of the *training* depth) or
        else on ``data`` (``train_*``)."""
        if "K" in data and data["images"].shape[-1] == self.config.image_size:
            self.model.default_K.copy_(data["K"])
        if eval_data is None:
            return {f"train_{k}": v for k, v in self.evaluate(data).items()}
        return {
            f"eval_{k}": v
            for k, v in self.evaluate(eval_data, baseline_depth=data["depth"]).items()
        }
