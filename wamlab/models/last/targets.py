"""Control-centric latent targets of LaST 1.0 (§III-D), precomputed offline.

§III-D.1-2: the future wrist-view frames of each arm at offsets ``delta_f = f H / F``
(``{t+2, t+4, t+6, t+8}`` for H = 8, F = 4) go through a frozen geometry encoder
(VGGT-Omega; here ``wamlab.encoders.registry.get_encoder("geometry")``) which gives
``R = 16`` register tokens per frame; the arms' latents are concatenated along the token
axis, ``Z = [Z_left, Z_right]``. §III-E z-normalises the targets. §IV-B.1 compares other
target encoders "pooled to 16 tokens per future timestep".

Per-frame tokens (:func:`encode_frames`, ``[N, 16, D]`` for every kind):

==================== ========================================= ===================
kind                 tokens of one wrist frame                  cpu size
==================== ========================================= ===================
geometry_registers   the geometry encoder's R registers         16 x 96
geometry_pooled      its patch tokens (8 x 8), 2 x 2 avg-pooled 16 x 96
reconstruction       the autoencoder latent (16 ch, 8 x 8),     16 x 16
                     2 x 2 avg-pooled, one token per cell
semantic             the DINO-style ViT's patch tokens (no CLS)  16 x 96
                     (8 x 8), 2 x 2 avg-pooled
==================== ========================================= ===================

Deviation: VGGT-Omega encodes the F future frames of an arm *jointly*; wamlab's stand-in
encodes frames independently (``wamlab.encoders.geometry``), so the F frames are stacked.

Because every frame of an episode is the future of some window, the tokens are computed
once per recorded frame (:func:`precompute_latents`, cached with
:func:`wamlab.cache.cached`) and gathered per window (:class:`LatentWindows`). z-scores use
the mean / std per (arm, token, channel) over the *training* episodes' frames only
(:class:`LatentTable`). Padding: a future frame past the episode end repeats the last
frame and is flagged in ``future.latent_is_pad`` (the model leaves it unsupervised).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F
from torch.utils.data import Dataset

from wamlab import keys
from wamlab.cache import cached
from wamlab.data.reader import WamDataset
from wamlab.encoders.registry import effective_preset, encoder_identity, get_encoder
from wamlab.models.last.model import FUTURE_LATENT
from wamlab.prepare import encoder_output

__all__ = [
    "ENCODER_OF",
    "POOLED_TOKENS",
    "TARGET_OUTPUTS",
    "LatentTable",
    "LatentWindows",
    "cached_latents",
    "encode_frames",
    "precompute_latents",
    "target_shape",
    "target_tokens",
]

ENCODER_OF = {
    "geometry_registers": "geometry",
    "geometry_pooled": "geometry",
    "reconstruction": "reconstruction",
    "semantic": "semantic",
}
POOLED_TOKENS = 16  # §IV-B.1: "pooled to 16 tokens per future timestep"
TARGET_OUTPUTS = {
    "geometry_registers": ("geometry", "registers"),
    "geometry_pooled": ("geometry", "patches"),
    "reconstruction": ("reconstruction", "latent"),
    "semantic": ("semantic", "tokens"),
}
"""kind -> (frozen encoder, its output that :func:`target_tokens` turns into the targets)."""


def _check_kind(kind: str) -> str:
    if kind not in ENCODER_OF:
        raise ValueError(f"latent target kind must be one of {sorted(ENCODER_OF)}, got {kind!r}")
    return ENCODER_OF[kind]


def _pool_grid(tokens: Tensor, n_out: int = POOLED_TOKENS) -> Tensor:
    """Row-major grid tokens ``[N, g*g, D]`` -> ``[N, n_out, D]`` by average pooling."""
    n, m, d = tokens.shape
    g = int(round(m**0.5))
    s = int(round(n_out**0.5))
    if g * g != m or s * s != n_out:
        raise ValueError(f"cannot pool {m} tokens to {n_out}: both must be square numbers")
    grid = tokens.transpose(1, 2).reshape(n, d, g, g)
    return F.adaptive_avg_pool2d(grid, s).flatten(2).transpose(1, 2)


def target_tokens(kind: str, output: Tensor) -> Tensor:
    """The target tokens ``[N, 16, D]`` of ``kind`` from the frozen encoder's output for the
    frames (``TARGET_OUTPUTS[kind]``, i.e. ``wamlab.prepare.encoder_output``): geometry
    registers as they are, geometry patch tokens or semantic patch tokens (CLS dropped)
    2 x 2 average-pooled, reconstruction latents ``[N, C, h, w]`` pooled to 4 x 4 cells."""
    _check_kind(kind)
    z = output.float()
    if kind == "geometry_registers":
        return z
    if kind == "geometry_pooled":
        return _pool_grid(z)
    if kind == "reconstruction":
        s = int(round(POOLED_TOKENS**0.5))
        return F.adaptive_avg_pool2d(z, s).flatten(2).transpose(1, 2)
    return _pool_grid(z[:, 1:])  # semantic: [N, 1 + P, D], CLS first


@torch.no_grad()
def encode_frames(kind: str, encoder: torch.nn.Module, images: Tensor) -> Tensor:
    """Frozen-encoder tokens of wrist frames: ``images [N, 3, H, W]`` -> ``[N, 16, D]``.

    ``images`` are uint8 or float in [0, 1] (the encoders resize them).
    """
    _check_kind(kind)
    name, output = TARGET_OUTPUTS[kind]
    return target_tokens(kind, encoder_output(name, output, encoder, images))


def target_shape(kind: str, preset: str = "cpu") -> tuple[int, int]:
    """``(R, D)``: tokens per frame and token width of ``kind`` (encodes one blank frame)."""
    enc = get_encoder(_check_kind(kind), preset, train_if_missing=True, progress=False)
    z = encode_frames(kind, enc, torch.zeros(1, 3, 64, 64))
    return int(z.shape[1]), int(z.shape[2])


def precompute_latents(dataset_root: str | Path, kind: str, cameras: Sequence[str],
                       out: str | Path, *, preset: str = "cpu", batch: int = 256) -> Path:
    """Encode every recorded frame of ``cameras`` into ``out/latents.npy``
    ``[total_frames, arms, R, D]`` float32 (row = the dataset's global ``index``)."""
    enc = get_encoder(_check_kind(kind), preset, train_if_missing=True, progress=False)
    ds = WamDataset(dataset_root)
    rows: list[np.ndarray] = []
    img_keys = [keys.image_key(c) for c in cameras]
    for ep in range(ds.num_episodes):
        data = ds.episode(ep, img_keys)
        per_arm = []
        for k in img_keys:
            frames = torch.from_numpy(np.ascontiguousarray(data[k])).permute(0, 3, 1, 2)  # uint8 [T, 3, H, W]
            chunks = [encode_frames(kind, enc, frames[i:i + batch]) for i in range(0, len(frames), batch)]
            per_arm.append(torch.cat(chunks).numpy())
        rows.append(np.stack(per_arm, axis=1))  # [T, arms, R, D]
    table = np.concatenate(rows).astype(np.float32)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "latents.tmp.npy"
    np.save(tmp, table)
    tmp.replace(out / "latents.npy")
    return out / "latents.npy"


def cached_latents(dataset_root: str | Path, kind: str, cameras: Sequence[str] = ("wrist_left", "wrist_right"),
                   *, preset: str = "cpu") -> Path:
    """:func:`precompute_latents` through the artifact cache (keyed by the dataset folder,
    which is itself a content-keyed artifact, the kind, cameras and the encoder checkpoint
    actually used: ``$WAMLAB_ENCODER_PRESET`` may replace the ``cpu`` preset)."""
    name = _check_kind(kind)
    used = effective_preset(preset)  # `wamlab figures --quick` swaps cpu for the test encoders
    config = {"dataset": str(Path(dataset_root).resolve()), "kind": kind, "cameras": list(cameras),
              "encoder": name, "encoder_key": encoder_identity(name, used)["key"], "preset": used}

    def build(work: Path) -> dict[str, Any]:
        path = precompute_latents(dataset_root, kind, cameras, work, preset=preset)
        shape = np.load(path, mmap_mode="r").shape
        return {"shape": list(shape)}

    return cached("last/latents", config, build, code=[__name__]) / "latents.npy"


class LatentTable:
    """Per-frame target tokens ``[frames, arms, R, D]``, z-scored with training-episode stats.

    Args:
        latents: the array (or the ``.npy`` path) of :func:`precompute_latents`.
        dataset: the :class:`~wamlab.data.reader.WamDataset` the rows index.
        train_episodes: episodes whose frames give the mean / std (per arm, token, channel).
        eps: std floor.
    """

    def __init__(self, latents: np.ndarray | str | Path, dataset: Any, train_episodes: Sequence[int],
                 eps: float = 1e-6) -> None:
        raw = np.load(latents) if isinstance(latents, str | Path) else np.asarray(latents)
        if raw.ndim != 4 or raw.shape[0] != dataset.num_frames:
            raise ValueError(f"latents must be [frames={dataset.num_frames}, arms, R, D], got {raw.shape}")
        rows = np.concatenate([np.arange(dataset.episode_range(int(e)).start, dataset.episode_range(int(e)).stop)
                               for e in train_episodes])
        ref = raw[rows].astype(np.float64)
        self.mean = ref.mean(axis=0)
        self.std = np.maximum(ref.std(axis=0), eps)
        self.z = ((raw - self.mean) / self.std).astype(np.float32)
        self.dataset = dataset

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(arms, R, D)``."""
        return tuple(self.z.shape[1:])  # type: ignore[return-value]

    def window(self, episode: int, t: int, offsets: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """``(z [F, arms, R, D], pad [F])`` for the frames ``t + offsets`` of ``episode``."""
        rng = self.dataset.episode_range(int(episode))
        n = rng.stop - rng.start
        idx = int(t) + np.asarray(offsets, dtype=np.int64)
        pad = idx >= n
        return self.z[rng.start + np.clip(idx, 0, n - 1)], pad


class LatentWindows(Dataset):
    """A :class:`~wamlab.data.windows.WindowDataset` plus ``future.latent``.

    Each sample gains ``future.latent [arms * F * R, D]`` (arm-major, then frame, then
    token: ``Z = [Z_left, Z_right]``) and ``future.latent_is_pad [F]``.
    """

    def __init__(self, windows: Any, table: LatentTable, offsets: Sequence[int]) -> None:
        self.windows, self.table, self.offsets = windows, table, tuple(int(o) for o in offsets)
        if windows.dataset is not table.dataset and windows.dataset.root != table.dataset.root:
            raise ValueError("LatentWindows: the windows and the latent table come from different datasets")

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, Any]:
        sample = dict(self.windows[i])
        ep, t = self.windows.locate(int(i))
        z, pad = self.table.window(ep, t, self.offsets)  # [F, arms, R, D]
        z = np.ascontiguousarray(z.transpose(1, 0, 2, 3)).reshape(-1, z.shape[-1])
        sample[FUTURE_LATENT] = torch.from_numpy(z)
        sample[keys.pad_key(FUTURE_LATENT)] = torch.from_numpy(pad)
        return sample
