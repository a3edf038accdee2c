"""Tokenized scene flow (FLOMO §3.3, Eq. 3): cumulative flow -> RGB -> frozen latents, and back.

1. **Cumulative scene flow** ``F_i = p_i - p_0`` (Eq. 2) of the query grid of a window,
   in the camera frame of its first frame (``wamlab.data.windows.WindowDataset`` with
   ``flow_window`` and ``flow_camera_key`` gives ``future.scene_flow [T, N, 3]``).
2. **RGB rendering**: each displacement channel is clipped to its global *per-dataset*
   1st / 99th percentile range ``[lo, hi]`` and rescaled to [0, 255]
   (:func:`wamlab.sim.sceneflow.flow_to_rgb`); :meth:`FlowTokenizer.from_flows` computes the
   range over the valid vectors of a dataset (``flow_percentiles``). Grid cells without a
   visible query point are rendered as zero flow (as the frozen encoder's flow corpus,
   ``wamlab.encoders.frames``, renders them). The ``G x G`` query grid is upsampled to the
   encoder's image size by pixel repetition (nearest), so one query point is one block.
3. **Encoding** with the frozen reconstruction encoder (``get_encoder("reconstruction")``,
   the stand-in for the Wan 2.2 VAE), the *same* encoder and latent space as video frames
   (:meth:`FlowTokenizer.encode_frames`): ``z^f [..., C, h, w]``. The VAE's temporal stride
   4 is replaced by keeping the latent frames at the window offsets ``flow_frames``
   (config), each encoded on its own.
4. **Decoding back** (visualisation): ``decode`` -> RGB in [0, 1] -> ``rgb_to_flow`` ->
   metric flow ``[..., S, S, 3]`` (continuous, no requantisation).

:func:`patchify` / :func:`unpatchify` turn latent frames into tokens and back (the
backbone's (1, p, p) patchifier; exact inverses of each other).

Round trip: for flow values inside ``[lo, hi]``, ``from_rgb(to_rgb(F))`` differs from
``F`` by at most ``(hi - lo) / 510`` per channel (half a quantisation step; tested).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from wamlab.sim.sceneflow import flow_percentiles, flow_to_rgb, rgb_to_flow

__all__ = ["FlowTokenizer", "flow_grid", "patchify", "unpatchify"]


def flow_grid(flow: np.ndarray, valid: np.ndarray | None, grid: int) -> np.ndarray:
    """Per-point flow ``[..., N, 3]`` (N = grid * grid, row-major) -> ``[..., G, G, 3]``.

    Cells where ``valid [..., N]`` is False (or the flow is NaN) get zero flow.
    """
    flow = np.asarray(flow, np.float32)
    if flow.shape[-1] != 3 or flow.shape[-2] != grid * grid:
        raise ValueError(f"flow must be [..., {grid * grid}, 3], got {flow.shape}")
    ok = np.isfinite(flow).all(-1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    out = np.where(ok[..., None], flow, 0.0).astype(np.float32)
    return out.reshape(*flow.shape[:-2], grid, grid, 3)


def patchify(z: Tensor, p: int) -> Tensor:
    """Latent frames ``[B, F, C, h, w]`` -> tokens ``[B, F * (h/p) * (w/p), C * p * p]``.

    Token order: frame-major, then patch rows, then patch columns; features ``(C, py, px)``.
    """
    if z.ndim != 5 or z.shape[-1] % p or z.shape[-2] % p:
        raise ValueError(f"z must be [B, F, C, h, w] with h, w divisible by {p}, got {tuple(z.shape)}")
    b, f, c, h, w = z.shape
    x = z.reshape(b, f, c, h // p, p, w // p, p).permute(0, 1, 3, 5, 2, 4, 6)
    return x.reshape(b, f * (h // p) * (w // p), c * p * p)


def unpatchify(tokens: Tensor, frames: int, channels: int, size: int, p: int) -> Tensor:
    """Inverse of :func:`patchify`: ``[B, F * (s/p)^2, C p^2]`` -> ``[B, F, C, s, s]``."""
    b = tokens.shape[0]
    g = size // p
    if tokens.shape[1:] != (frames * g * g, channels * p * p):
        raise ValueError(f"tokens must be [B, {frames * g * g}, {channels * p * p}], got {tuple(tokens.shape)}")
    x = tokens.reshape(b, frames, g, g, channels, p, p).permute(0, 1, 4, 2, 5, 3, 6)
    return x.reshape(b, frames, channels, size, size)


class FlowTokenizer:
    """Scene flow <-> RGB (percentile clipping) <-> frozen-encoder latents (see module doc).

    Args:
        lo, hi: per-channel clipping range ``[3]`` (metres).
        encoder: the frozen reconstruction encoder (``encode(img) -> [..., C, h, w]``,
            ``decode(z) -> [..., 3, S, S]``, ``image_size``); only needed to encode/decode.
    """

    def __init__(self, lo: Sequence[float], hi: Sequence[float], encoder: nn.Module | None = None) -> None:
        self.lo = np.asarray(lo, np.float64).reshape(3)
        self.hi = np.asarray(hi, np.float64).reshape(3)
        if np.any(self.hi <= self.lo):
            raise ValueError(f"FlowTokenizer: hi must exceed lo per channel, got lo={self.lo}, hi={self.hi}")
        self.encoder = encoder

    @classmethod
    def from_flows(cls, flows: np.ndarray | Sequence[np.ndarray], masks=None, q: tuple[float, float] = (1.0, 99.0),
                   encoder: nn.Module | None = None) -> FlowTokenizer:
        """Range = the 1st / 99th percentile of the (masked) flow vectors of a dataset."""
        lo, hi = flow_percentiles(flows, q=q, masks=masks)
        return cls(lo, hi, encoder)

    def state_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist()}

    # -- RGB
    def to_rgb(self, flow: np.ndarray) -> np.ndarray:
        """``[..., 3]`` metres -> uint8 ``[..., 3]`` (clipped to [lo, hi], rescaled)."""
        return flow_to_rgb(flow, self.lo, self.hi)

    def from_rgb(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 (or float in 0..255) ``[..., 3]`` -> metres ``[..., 3]``."""
        return rgb_to_flow(rgb, self.lo, self.hi)

    def quantisation_error(self) -> np.ndarray:
        return (self.hi - self.lo) / 510.0

    # -- latents
    def _enc(self) -> nn.Module:
        if self.encoder is None:
            raise RuntimeError("FlowTokenizer has no encoder: pass encoder= to encode or decode")
        return self.encoder

    def rgb_images(self, flow_grid_: np.ndarray) -> Tensor:
        """Flow grids ``[..., G, G, 3]`` -> float RGB images ``[..., 3, S, S]`` in [0, 1]
        at the encoder's size (nearest upsampling of the grid)."""
        rgb = torch.from_numpy(self.to_rgb(flow_grid_)).float().div_(255.0)
        x = rgb.movedim(-1, -3)  # [..., 3, G, G]
        size = int(getattr(self._enc(), "image_size", x.shape[-1]))
        g = x.shape[-1]
        if size != g:
            lead = x.shape[:-3]
            x = torch.nn.functional.interpolate(x.reshape(-1, 3, g, g), size=(size, size), mode="nearest")
            x = x.reshape(*lead, 3, size, size)
        return x

    @torch.no_grad()
    def encode_flow(self, flow_grid_: np.ndarray) -> Tensor:
        """Flow grids ``[..., G, G, 3]`` (metres) -> latents ``[..., C, h, w]`` (Eq. 3)."""
        return self._enc().encode(self.rgb_images(flow_grid_))

    @torch.no_grad()
    def encode_frames(self, images: Tensor) -> Tensor:
        """Video frames ``[..., 3, H, W]`` (uint8 or float in [0, 1]) -> latents ``[..., C, h, w]``."""
        return self._enc().encode(images)

    @torch.no_grad()
    def decode_flow(self, z: Tensor) -> np.ndarray:
        """Flow latents ``[..., C, h, w]`` -> metric flow ``[..., S, S, 3]`` (visualisation)."""
        rgb = self._enc().decode(z).movedim(-3, -1).double().numpy() * 255.0
        return self.from_rgb(rgb)

    @torch.no_grad()
    def decode_frames(self, z: Tensor) -> Tensor:
        """Latents ``[..., C, h, w]`` -> RGB ``[..., 3, S, S]`` in [0, 1]."""
        return self._enc().decode(z)
