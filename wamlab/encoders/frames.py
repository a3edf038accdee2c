"""A deterministic frame corpus from the simulator, for training the stand-in encoders.

The frozen encoders of the papers (DINO for Being-M0.7, the Wan video VAE for FLOMO,
VGGT-Omega for LaST) were pretrained on internet-scale data. wamlab's stand-ins
(``semantic``, ``reconstruction``, ``geometry`` in this package) are trained instead on
frames of wamlab's own simulator, collected here:

* the scripted experts (``wamlab.sim.experts``) run over several tasks x seeds, with
  the world randomised along ``randomize`` (default: object appearance, background,
  positions and distractors, so the encoders see the appearance variation of the OOD
  axes of FLOMO / LaST);
* every ``stride``-th control step, the RGB image of every camera in ``cameras`` (head
  and both wrists by default) is kept, with metric depth when ``depth`` is set, its
  intrinsics ``K``, and its (task, seed, step, camera) labels;
* optionally (``flow_every > 0``) windows of ``flow_T`` frames of ground-truth cumulative
  3-D scene flow of ``flow_camera`` (``wamlab.sim.sceneflow.SceneFlowRecorder``, FLOMO
  Eq. 2) start every ``flow_every`` steps; the frames at offsets ``flow_keep`` are kept.
  ``FrameCorpus.flow_rgb()`` renders them as RGB with the corpus-wide 1st/99th
  percentile range (FLOMO §3.3), the images FLOMO feeds its video VAE.

Determinism: ``World.reset(seed)`` draws every randomisation from the seed, the experts
are deterministic state machines and rendering is deterministic on one machine, so one
``FrameCorpusConfig`` gives the same arrays every time (different OpenGL drivers may
differ by a few pixel levels).

Caching: :func:`collect_frames` stores the corpus as an uncompressed ``.npz`` under
``<wamlab cache dir>/encoders/frames/<key>.npz`` (``$WAMLAB_CACHE`` or
``~/.cache/wamlab``). ``key`` = the first 16 hex digits of SHA-256 over the JSON of the
config, :data:`FRAMES_VERSION` (bump it when this collection code changes) and
``wamlab.__version__``. The file is written atomically (temp file + rename,
``wamlab.io.atomic_write``), so concurrent collectors never see half a file.

Arrays of a :class:`FrameCorpus` (``N`` frames, ``M`` flow frames, ``S = image_size``):
``images uint8 [N, S, S, 3]``, ``depth float16 [N, S, S] | None`` (metres along the
optical axis, background = far plane), ``K float32 [N, 3, 3]``, ``camera / task int16
[N]`` (indices into ``cameras`` / ``tasks``), ``seed / step int32 [N]``, ``flow float16
[M, S, S, 3]`` (camera frame of the window's first frame, metres), ``flow_valid bool
[M, S, S]`` (a query point exists there and is visible), ``flow_seed / flow_task [M]``,
``flow_lo / flow_hi [3]``.

:func:`to_float_images` is the one image-input convention of the encoders: ``[..., 3, H,
W]`` uint8 (0..255) or float in [0, 1], resized to the encoder's size, returned as float
``[B, 3, S, S]`` plus the leading shape.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

import wamlab
from wamlab.cache import is_stale
from wamlab.io import atomic_write
from wamlab.sim.assets import cache_dir
from wamlab.sim.experts import run_episode
from wamlab.sim.sceneflow import SceneFlowRecorder, flow_percentiles, flow_to_rgb, scatter_to_grid
from wamlab.sim.world import World, WorldConfig

__all__ = [
    "FRAMES_VERSION",
    "FrameCorpus",
    "FrameCorpusConfig",
    "collect_frames",
    "corpus_key",
    "corpus_path",
    "load_corpus",
    "to_float_images",
]

log = logging.getLogger(__name__)

FRAMES_VERSION = "1"
"""Part of every corpus cache key: bump when the collection procedure changes."""

DEFAULT_TASKS = (
    "PutInBowl",
    "PushToMark",
    "CloseCabinet",
    "MovePick",
    "BoxStowing",
    "ObjectSorting",
)


@dataclass(frozen=True)
class FrameCorpusConfig:
    """What to collect (see the module docstring). Frozen: it is a cache key."""

    tasks: tuple[str, ...] = DEFAULT_TASKS
    seeds: tuple[int, ...] = (0, 1, 2)
    embodiment: str = "robot"
    cameras: tuple[str, ...] = ("head", "wrist_left", "wrist_right")
    randomize: tuple[str, ...] = ("position", "object", "background", "distractors")
    image_size: int = 64
    max_steps: int = 150  # control steps per episode at most (the expert may finish earlier)
    stride: int = 3  # keep every stride-th control step
    depth: bool = True
    flow_every: int = 0  # start a scene-flow window every flow_every steps (0: no flow)
    flow_T: int = 16  # window length (FLOMO T = 16)
    flow_keep: tuple[int, ...] = (5, 10, 15)  # window offsets whose cumulative flow is kept
    flow_camera: str = "head"

    def __post_init__(self):
        for name in ("tasks", "seeds", "cameras", "randomize", "flow_keep"):
            value = getattr(self, name)
            if isinstance(value, str | int):
                value = (value,)
            object.__setattr__(self, name, tuple(value))
        if not self.tasks or not self.seeds or not self.cameras:
            raise ValueError("FrameCorpusConfig: tasks, seeds and cameras must be non-empty")
        for name in ("image_size", "max_steps", "stride", "flow_T"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"FrameCorpusConfig: {name} must be a positive int, got {v!r}")
        if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ValueError(
                f"FrameCorpusConfig: seeds must be non-negative ints, got {self.seeds}"
            )
        if self.flow_every < 0:
            raise ValueError(f"FrameCorpusConfig: flow_every must be >= 0, got {self.flow_every}")
        if self.flow_every and self.flow_every < self.flow_T:
            raise ValueError(
                "FrameCorpusConfig: flow_every must be >= flow_T (windows do not overlap)"
            )
        if any(not 0 < t < self.flow_T for t in self.flow_keep):
            raise ValueError(
                f"FrameCorpusConfig: flow_keep offsets must lie in [1, {self.flow_T - 1}]"
            )


def _sha(payload) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def corpus_key(config: FrameCorpusConfig) -> str:
    """Cache key of a corpus: hash of the config, :data:`FRAMES_VERSION` and wamlab's version."""
    return _sha(
        {
            "config": dataclasses.asdict(config),
            "frames": FRAMES_VERSION,
            "wamlab": wamlab.__version__,
        }
    )


def corpus_path(config: FrameCorpusConfig) -> Path:
    """``<cache dir>/encoders/frames/<key>.npz``."""
    return cache_dir() / "encoders" / "frames" / f"{corpus_key(config)}.npz"


# ----------------------------------------------------------------------------- corpus

_OPTIONAL = ("depth", "flow", "flow_valid", "flow_lo", "flow_hi", "flow_seed", "flow_task")


@dataclass
class FrameCorpus:
    """Frames and labels (see the module docstring for the arrays and their shapes)."""

    images: np.ndarray
    camera: np.ndarray
    task: np.ndarray
    seed: np.ndarray
    step: np.ndarray
    K: np.ndarray
    cameras: tuple[str, ...]
    tasks: tuple[str, ...]
    depth: np.ndarray | None = None
    flow: np.ndarray | None = None
    flow_valid: np.ndarray | None = None
    flow_lo: np.ndarray | None = None
    flow_hi: np.ndarray | None = None
    flow_seed: np.ndarray | None = None
    flow_task: np.ndarray | None = None
    key: str = ""
    config: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> int:
        return int(self.images.shape[1])

    @property
    def num_flow(self) -> int:
        return 0 if self.flow is None else int(self.flow.shape[0])

    def indices(self, cameras: tuple[str, ...] | list[str] | str | None = None) -> np.ndarray:
        """Indices of the frames of the named cameras (all frames for ``None``)."""
        if cameras is None:
            return np.arange(len(self))
        if isinstance(cameras, str):
            cameras = (cameras,)
        unknown = [c for c in cameras if c not in self.cameras]
        if unknown:
            raise ValueError(f"FrameCorpus has no cameras {unknown}; it has {list(self.cameras)}")
        ids = [self.cameras.index(c) for c in cameras]
        return np.flatnonzero(np.isin(self.camera, ids))

    def image_tensor(self, idx: np.ndarray | None = None) -> Tensor:
        """Images as ``uint8 [n, 3, S, S]`` (channels first, the encoders' input layout)."""
        im = self.images if idx is None else self.images[idx]
        return torch.from_numpy(np.ascontiguousarray(im)).permute(0, 3, 1, 2).contiguous()

    def depth_tensor(self, idx: np.ndarray | None = None) -> Tensor:
        """Depth as ``float32 [n, S, S]`` (metres)."""
        if self.depth is None:
            raise ValueError("this FrameCorpus has no depth (collect with depth=True)")
        d = self.depth if idx is None else self.depth[idx]
        return torch.from_numpy(np.asarray(d, np.float32))

    def flow_rgb(self) -> np.ndarray:
        """Scene flow rendered as RGB (FLOMO §3.3): ``uint8 [M, S, S, 3]``; cells without a
        visible query point show zero flow. Empty ``[0, S, S, 3]`` without flow."""
        if self.flow is None or self.num_flow == 0:
            return np.zeros((0, self.image_size, self.image_size, 3), np.uint8)
        f = np.where(self.flow_valid[..., None], self.flow.astype(np.float32), 0.0)
        return flow_to_rgb(f, self.flow_lo, self.flow_hi)

    def split_by_seed(self, seeds) -> tuple[FrameCorpus, FrameCorpus]:
        """``(frames whose episode seed is not in seeds, frames whose seed is)`` -- e.g. a
        held-out split by episode; flow frames are split the same way. Keys get a suffix."""
        seeds = np.asarray(list(seeds))
        out = []
        for held in (False, True):
            keep = np.isin(self.seed, seeds) == held
            sub = dataclasses.replace(
                self, images=self.images[keep], camera=self.camera[keep], task=self.task[keep],
                seed=self.seed[keep], step=self.step[keep], K=self.K[keep],
                depth=None if self.depth is None else self.depth[keep],
                key=f"{self.key}-{'held' if held else 'rest'}{seeds.tolist()}",
            )  # fmt: skip
            if self.flow is not None and self.flow_seed is not None:
                fk = np.isin(self.flow_seed, seeds) == held
                sub.flow, sub.flow_valid = self.flow[fk], self.flow_valid[fk]
                sub.flow_seed, sub.flow_task = self.flow_seed[fk], self.flow_task[fk]
            out.append(sub)
        return out[0], out[1]

    @classmethod
    def from_arrays(
        cls,
        images: np.ndarray,
        depth: np.ndarray | None = None,
        K: np.ndarray | None = None,
        camera_name: str = "synthetic",
    ) -> FrameCorpus:
        """A corpus from raw arrays (``images uint8 [N, S, S, 3]``, optional ``depth [N, S,
        S]``), e.g. synthetic data in tests; its ``key`` hashes the array bytes."""
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(
                f"images must be uint8 [N, S, S, 3], got {images.dtype} {images.shape}"
            )
        n, s = images.shape[0], images.shape[1]
        if depth is not None:
            depth = np.asarray(depth, np.float16)
            if depth.shape != images.shape[:3]:
                raise ValueError(f"depth must be [N, S, S] = {images.shape[:3]}, got {depth.shape}")
        if K is None:
            f = (s / 2) / np.tan(np.radians(45.0) / 2)
            K = np.array([[f, 0, s / 2], [0, f, s / 2], [0, 0, 1]], np.float32)
        K = np.broadcast_to(np.asarray(K, np.float32), (n, 3, 3)).copy()
        h = hashlib.sha256(images.tobytes())
        if depth is not None:
            h.update(depth.tobytes())
        h.update(K.tobytes())
        zeros = np.zeros(n, np.int16)
        return cls(
            images=images, camera=zeros, task=zeros.copy(), seed=np.zeros(n, np.int32),
            step=np.arange(n, dtype=np.int32), K=K, cameras=(camera_name,), tasks=("synthetic",),
            depth=depth, key="arrays-" + h.hexdigest()[:16], config={"from_arrays": True},
        )  # fmt: skip

    # --------------------------------------------------------------- (de)serialisation

    def _arrays(self) -> dict[str, np.ndarray]:
        out = {
            "images": self.images, "camera": self.camera, "task": self.task, "seed": self.seed,
            "step": self.step, "K": self.K,
            "meta": np.array(json.dumps({
                "cameras": list(self.cameras), "tasks": list(self.tasks), "key": self.key,
                "config": self.config,
            })),
        }  # fmt: skip
        for name in _OPTIONAL:
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    def save(self, path: str | Path) -> Path:
        """Write the corpus as ``.npz`` atomically."""
        buf = io.BytesIO()
        np.savez(buf, **self._arrays())
        with atomic_write(path, "wb") as f:
            f.write(buf.getbuffer())
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> FrameCorpus:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            opt = {n: z[n] for n in _OPTIONAL if n in z}
            return cls(
                images=z["images"], camera=z["camera"], task=z["task"], seed=z["seed"],
                step=z["step"], K=z["K"], cameras=tuple(meta["cameras"]), tasks=tuple(meta["tasks"]),
                key=meta["key"], config=meta["config"], **opt,
            )  # fmt: skip


# ----------------------------------------------------------------------------- collection


class _FlowWindows:
    """Scene-flow windows of one episode, driven from ``run_episode``'s ``on_step``."""

    def __init__(self, config: FrameCorpusConfig):
        self.cfg = config
        self.rec = None
        self.flows: list[np.ndarray] = []
        self.valid: list[np.ndarray] = []

    def on_step(self, world) -> None:
        cfg = self.cfg
        if self.rec is None:
            if (world.steps - 1) % cfg.flow_every == 0:
                s = cfg.image_size
                self.rec = SceneFlowRecorder(
                    world.renderer, cfg.flow_camera, T=cfg.flow_T, grid=(s, s)
                )
                self.rec.start(world.model, world.data)
            return
        if self.rec.step(world.model, world.data):
            win = self.rec.result()
            flow, valid = scatter_to_grid(win.flow, win.query)  # [T, S, S, 3], [S, S]
            vis, _ = scatter_to_grid(win.visible[..., None].astype(np.float32), win.query)
            for t in cfg.flow_keep:
                self.flows.append(flow[t].astype(np.float16))
                self.valid.append(valid & (vis[t, ..., 0] > 0.5))
            self.rec = None


def _collect(config: FrameCorpusConfig, progress: bool) -> FrameCorpus:
    cfg = config
    images, depth, K, cam, task, seed, step = [], [], [], [], [], [], []
    flows, flow_valid, flow_seed, flow_task = [], [], [], []
    episodes = [(ti, t, s) for ti, t in enumerate(cfg.tasks) for s in cfg.seeds]
    bar = tqdm(episodes, desc="frames", disable=not progress, leave=False)
    for ti, task_name, sd in bar:
        world = World(WorldConfig(
            task=task_name, embodiment=cfg.embodiment, randomize=cfg.randomize, cameras=cfg.cameras,
            image_size=cfg.image_size, depth=cfg.depth, max_steps=cfg.max_steps,
        ))  # fmt: skip
        flow_rec = _FlowWindows(cfg) if cfg.flow_every else None

        def on_step(w, _action, ti=ti, sd=sd, flow_rec=flow_rec):
            if flow_rec is not None:
                flow_rec.on_step(w)
            if w.steps % cfg.stride:
                return
            obs = w.observation()
            for ci, c in enumerate(cfg.cameras):
                images.append(obs["images"][c])
                if cfg.depth:
                    depth.append(obs["depth"][c].astype(np.float16))
                K.append(w.renderer.intrinsics(c).astype(np.float32))
                cam.append(ci)
                task.append(ti)
                seed.append(sd)
                step.append(w.steps)

        try:
            run_episode(world, seed=sd, max_steps=cfg.max_steps, on_step=on_step)
        finally:
            world.close()
        if flow_rec is not None:
            flows += flow_rec.flows
            flow_valid += flow_rec.valid
            flow_seed += [sd] * len(flow_rec.flows)
            flow_task += [ti] * len(flow_rec.flows)
        bar.set_postfix(frames=len(images))
    if not images:
        raise RuntimeError(
            f"frame collection kept no frames (max_steps={cfg.max_steps}, stride={cfg.stride})"
        )
    s = cfg.image_size
    out = FrameCorpus(
        images=np.stack(images), camera=np.asarray(cam, np.int16), task=np.asarray(task, np.int16),
        seed=np.asarray(seed, np.int32), step=np.asarray(step, np.int32), K=np.stack(K),
        cameras=tuple(cfg.cameras), tasks=tuple(cfg.tasks),
        depth=np.stack(depth) if cfg.depth else None,
        key=corpus_key(cfg), config=dataclasses.asdict(cfg),
    )  # fmt: skip
    if cfg.flow_every:
        out.flow = np.stack(flows) if flows else np.zeros((0, s, s, 3), np.float16)
        out.flow_valid = np.stack(flow_valid) if flow_valid else np.zeros((0, s, s), bool)
        out.flow_seed = np.asarray(flow_seed, np.int32)
        out.flow_task = np.asarray(flow_task, np.int16)
        if out.flow_valid.any():
            lo, hi = flow_percentiles(out.flow.astype(np.float32), masks=out.flow_valid)
        else:
            lo, hi = np.full(3, -1e-3), np.full(3, 1e-3)
        out.flow_lo, out.flow_hi = lo.astype(np.float64), hi.astype(np.float64)
    return out


def collect_frames(
    config: FrameCorpusConfig | None = None, *, cache: bool = True, progress: bool = False
) -> FrameCorpus:
    """The corpus of ``config`` (default ``FrameCorpusConfig()``), from the cache or collected.

    With ``cache`` the ``.npz`` at :func:`corpus_path` is read if present, else the corpus
    is collected and written there atomically; a corrupt cache file is re-collected.
    """
    config = config or FrameCorpusConfig()
    path = corpus_path(config)
    if cache and path.is_file() and not is_stale(path):  # stale: `wamlab figures --fresh`
        try:
            return FrameCorpus.load(path)
        except Exception as exc:  # a cache is only a cache
            log.warning("frame corpus cache %s is unreadable (%s); collecting again", path, exc)
    t0 = time.perf_counter()
    corpus = _collect(config, progress)
    log.info(
        "collected %d frames (+%d flow) in %.1f s",
        len(corpus),
        corpus.num_flow,
        time.perf_counter() - t0,
    )
    if cache:
        corpus.save(path)
    return corpus


def load_corpus(config: FrameCorpusConfig) -> FrameCorpus:
    """The cached corpus of ``config``; FileNotFoundError if it was never collected."""
    path = corpus_path(config)
    if not path.is_file():
        raise FileNotFoundError(f"no cached frame corpus {path}; run collect_frames(config) first")
    return FrameCorpus.load(path)


# ----------------------------------------------------------------------------- image input


def to_float_images(images: Tensor, size: int | None = None) -> tuple[Tensor, tuple[int, ...]]:
    """``[..., 3, H, W]`` uint8 (0..255) or float in [0, 1] -> ``(float [B, 3, size, size], lead)``.

    ``lead`` is the leading shape (``images.shape[:-3]``) so callers can restore it. A
    different resolution is resized (bilinear, antialiased).
    """
    if not isinstance(images, Tensor):
        images = torch.as_tensor(np.asarray(images))
    if images.ndim < 4 or images.shape[-3] != 3:
        raise ValueError(
            f"images must be [..., 3, H, W] (channels first), got {tuple(images.shape)}"
        )
    lead = tuple(images.shape[:-3])
    x = images.reshape(-1, *images.shape[-3:])
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    if size is not None and x.shape[-2:] != (size, size):
        x = F.interpolate(
            x, size=(size, size), mode="bilinear", align_corners=False, antialias=True
        )
    return x, lead
