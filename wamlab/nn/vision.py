"""A small convolutional image encoder shared by the baselines and any model that needs one.

``ConvEncoder(in_ch=3, width, out_dim, image_size=64)`` maps images ``[B, C, H, W]``
(float in [0, 1], or uint8 in [0, 255]) to one feature vector ``[B, out_dim]``:

1. images are resized to ``image_size`` x ``image_size`` if they differ (bilinear,
   antialiased) and mapped from [0, 1] to [-1, 1];
2. a stem conv (3x3, stride 2) and ``n_stages`` stages, each a stride-2 3x3 conv followed
   by a residual 3x3 conv, GroupNorm + SiLU throughout; stage ``i`` has
   ``width * 2**min(i + 1, 2)`` channels; the default ``n_stages`` brings the grid to
   about 8x8 (2 stages for 64 px: 64 -> 32 -> 16 -> 8);
3. pooling: ``"spatial_softmax"`` (Levine et al. 2016 / Diffusion Policy: a 1x1 conv to
   ``num_keypoints`` maps, a softmax over positions with a learned temperature, and
   the expected ``(x, y)`` of each map in [-1, 1]) or ``"avg"`` (global average pooling);
4. a linear projection to ``out_dim``.

GroupNorm (never BatchNorm) keeps every output a function of its own sample, so
results do not depend on the batch (and DDP equals single-process training).

``feature_map(x) -> [B, C, h, w]`` and ``tokens(x) -> [B, h*w, C]`` expose the grid before
pooling for models that attend over spatial features (e.g. MIMO's decoder).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ConvEncoder", "SpatialSoftmax", "camera_encoders", "grid_encoder"]


def _groups(channels: int) -> int:
    for g in (8, 4, 2, 1):
        if channels % g == 0:
            return g
    return 1  # pragma: no cover


class _ConvNormAct(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int, stride: int = 1) -> None:
        super().__init__(
            nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False),
            nn.GroupNorm(_groups(out_ch), out_ch),
            nn.SiLU(),
        )


class _Stage(nn.Module):
    """Downsample by 2 (strided conv), then one residual conv."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.down = _ConvNormAct(in_ch, out_ch, stride=2)
        self.res = _ConvNormAct(out_ch, out_ch)

    def forward(self, x: Tensor) -> Tensor:
        x = self.down(x)
        return x + self.res(x)


class SpatialSoftmax(nn.Module):
    """Feature map ``[B, C, h, w]`` -> expected keypoint coordinates ``[B, 2 * K]``.

    A 1x1 conv gives ``K`` maps (``K = num_keypoints``, or ``C`` with no conv when
    ``num_keypoints`` is None); each is softmax-normalised over the ``h * w`` positions
    (logits divided by a learned temperature, initialised to 1) and its expected
    ``(x, y)`` on a [-1, 1] grid is returned, ``x`` first, keypoint by keypoint.
    """

    def __init__(self, in_ch: int, num_keypoints: int | None = 32) -> None:
        super().__init__()
        # no bias: a per-map constant cancels in the softmax (its gradient is pure rounding noise)
        self.proj = nn.Conv2d(in_ch, num_keypoints, 1, bias=False) if num_keypoints else None
        self.num_keypoints = num_keypoints or in_ch
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: Tensor) -> Tensor:
        if self.proj is not None:
            x = self.proj(x)
        b, k, h, w = x.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        logits = x.reshape(b, k, h * w) / self.log_temperature.exp()
        p = torch.softmax(logits, dim=-1)  # [B, K, h*w]
        ex = (p * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (p * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(b, 2 * k)


class ConvEncoder(nn.Module):
    """Images ``[B, in_ch, H, W]`` -> features ``[B, out_dim]`` (see the module docstring).

    Args:
        in_ch: image channels (3 for RGB).
        width: channels of the stem (stages: ``2 * width``, then ``4 * width``).
        out_dim: size of the output vector.
        image_size: side the input is resized to (a no-op when it already matches).
        pooling: ``"spatial_softmax"`` or ``"avg"``.
        num_keypoints: maps of the spatial softmax.
        n_stages: stride-2 stages after the stride-2 stem (default:
            ``round(log2(image_size / 16))``, at least 1).
    """

    def __init__(
        self,
        in_ch: int = 3,
        width: int = 32,
        out_dim: int = 128,
        image_size: int = 64,
        pooling: str = "spatial_softmax",
        num_keypoints: int = 32,
        n_stages: int | None = None,
    ) -> None:
        super().__init__()
        for name, v in (("in_ch", in_ch), ("width", width), ("out_dim", out_dim), ("image_size", image_size)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ConvEncoder: {name} must be a positive int, got {v!r}")
        if pooling not in ("spatial_softmax", "avg"):
            raise ValueError(f"ConvEncoder: pooling must be 'spatial_softmax' or 'avg', got {pooling!r}")
        if n_stages is None:
            n_stages = max(1, round(math.log2(max(image_size, 2) / 16)))
        if n_stages < 1:
            raise ValueError(f"ConvEncoder: n_stages must be >= 1, got {n_stages}")
        self.in_ch, self.image_size, self.out_dim, self.pooling = in_ch, image_size, out_dim, pooling
        self.stem = _ConvNormAct(in_ch, width, stride=2)
        stages, ch = [], width
        for i in range(n_stages):
            nxt = width * 2 ** min(i + 1, 2)
            stages.append(_Stage(ch, nxt))
            ch = nxt
        self.stages = nn.Sequential(*stages)
        self.feature_dim = ch
        self.grid_size = image_size
        for _ in range(n_stages + 1):
            self.grid_size = (self.grid_size - 1) // 2 + 1
        if pooling == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax(ch, num_keypoints)
            pooled = 2 * self.pool.num_keypoints
        else:
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = ch
        self.head = nn.Sequential(nn.Linear(pooled, out_dim), nn.LayerNorm(out_dim))

    def preprocess(self, images: Tensor) -> Tensor:
        """uint8 -> float [0, 1]; resize to ``image_size``; map to [-1, 1]."""
        if images.ndim != 4 or images.shape[1] != self.in_ch:
            raise ValueError(
                f"ConvEncoder: images must be [B, {self.in_ch}, H, W], got {tuple(images.shape)}"
            )
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              align_corners=False, antialias=True)
        return x * 2.0 - 1.0

    def feature_map(self, images: Tensor) -> Tensor:
        """``[B, feature_dim, grid, grid]`` before pooling."""
        return self.stages(self.stem(self.preprocess(images)))

    def tokens(self, images: Tensor) -> Tensor:
        """``[B, grid * grid, feature_dim]`` spatial tokens (row-major)."""
        return self.feature_map(images).flatten(2).transpose(1, 2)

    def forward(self, images: Tensor) -> Tensor:
        return self.head(self.pool(self.feature_map(images)))


def grid_encoder(width: int, image_size: int) -> ConvEncoder:
    """A 3-channel ConvEncoder used only for its feature grid (``tokens()`` / ``feature_map()``):
    the pooling head is dropped so no parameter sits unused (DDP) or inflates the count."""
    enc = ConvEncoder(3, width, 1, image_size, pooling="avg")
    enc.pool = nn.Identity()
    enc.head = nn.Identity()
    return enc


def camera_encoders(
    cameras: Sequence[str], make: Callable[[], nn.Module], *, share: bool = False
) -> nn.ModuleDict:
    """One encoder per camera (independent weights), or one module shared by all cameras.

    ``make()`` builds a fresh encoder; with ``share`` it is called once and the same
    module is registered under every camera name (so its parameters count once).
    """
    if share and cameras:
        shared = make()
        return nn.ModuleDict({cam: shared for cam in cameras})
    return nn.ModuleDict({cam: make() for cam in cameras})
