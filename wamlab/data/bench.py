"""``wamlab bench data``: dataset writer throughput, window loading, and a model to feed.

On a synthetic dataset (two 64x64 RGB cameras, 32-D state and action, 22-D motion;
``quick``: 3 episodes of 60 frames, else 12 of 150, i.e. 1,800 samples):

* ``writer_frames_per_s``: :meth:`DatasetWriter.add_episode` (validation, PNG encoding,
  stats, staging) plus :meth:`~DatasetWriter.finalize`, frames per second;
* ``loader_w{0,2}_samples_per_s``: a ``DataLoader`` over :class:`WindowDataset`
  (K = 2 context frames of both cameras, H = 16 actions, LaST-style future wrist frames
  at t+2, t+4, t+6, t+8: 8 image frames per sample), batch 32, shuffled, with 0 and 2
  (persistent) worker processes, over a second epoch (decoded frames cached);
  ``loader_w{0,2}_cold_samples_per_s``: over the first epoch after its first batch
  (parquet reads, each image decoded once per process);
* ``model_step_ms``: one AdamW training step of a small policy (8x8 patch embedding +
  conv + MLP, both cameras' context frames and the state -> action chunk) on such a
  batch with torch's default threads, ``model_step_ms_1_thread`` with one (on the busy
  2-core box two threads were ~10x slower than one), and
  ``model_samples_per_s = 32 / faster step``;
* ``loader_keeps_model_fed``: best loader rate / model rate (>= 1: the loader keeps
  up). On the 2-core CPU the workers share cores with the training step, so the real
  margin is lower than this ratio suggests.

Collection (:func:`wamlab.data.collect.collect`, the scripted expert of ``PutInBowl`` on
the G1, three 64x64 RGB cameras; ``quick``: 2 episodes of at most 10 steps, else 4 of
at most 60): ``collect_w{1,2}_frames_per_s`` (recorded frames / wall time of the whole
call: worker start-up, simulation, rendering, PNG encoding, staging, finalize) with 1 and
2 worker processes, ``collect_w{1,2}_frames_per_s_per_worker`` (that / workers) and, not
in ``quick``, ``collect_w1_tracks_depth_frames_per_s`` (also depth of the three cameras
and 32 x 32 head-camera point tracks).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from wamlab import keys
from wamlab.bench import suite, timeit
from wamlab.data import DatasetWriter, WamDataset, WindowDataset, collate, wamlab_features
from wamlab.data.collect import CollectConfig, collect

BATCH = 32
HORIZON = 16
CONTEXT = 2
FUTURE = (2, 4, 6, 8)


def synthetic_dataset(root: Path, episodes: int, length: int, seed: int = 0) -> float:
    """Write the bench dataset; returns the writer's frames/s."""
    feats = wamlab_features(state_dim=32, action_dim=32, cameras=("head", "wrist_left"),
                            image_hw=(64, 64))
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:64, 0:64]
    t0 = time.perf_counter()
    w = DatasetWriter(root, 30, feats)
    for _ in range(episodes):
        frames: dict[str, Any] = {}
        phase = np.arange(length)[:, None, None]
        base = ((xx[None] + yy[None] + 2 * phase) % 64 * 4).astype(np.uint8)
        for cam in ("head", "wrist_left"):
            img = np.stack([base, np.roll(base, 7, 2), np.roll(base, 13, 1)], -1)
            noise = rng.integers(0, 8, img.shape, dtype=np.uint8)
            frames[keys.image_key(cam)] = img + noise
        frames[keys.OBS_STATE] = rng.standard_normal((length, 32)).astype(np.float32)
        frames[keys.OBS_MOTION] = rng.standard_normal((length, 22)).astype(np.float32)
        frames[keys.ACTION] = rng.standard_normal((length, 32)).astype(np.float32)
        frames[keys.ACTION_AVAILABLE] = np.ones(length, bool)
        frames[keys.SUBTASK_INDEX] = np.zeros(length, np.int64)
        frames[keys.SUBTASK] = "pick"
        frames[keys.EMBODIMENT] = "robot"
        w.add_episode(frames, "pick up the apple")
    w.finalize()
    return episodes * length / (time.perf_counter() - t0)


def _policy():
    class SmallPolicy(nn.Module):
        """Both cameras' K context frames -> patch/conv features; + state -> action chunk."""

        def __init__(self):
            super().__init__()
            self.conv = nn.Sequential(  # ViT-style 8x8 patch embedding, then a 3x3 conv
                nn.Conv2d(3, 64, 8, stride=8), nn.GELU(),
                nn.Conv2d(64, 64, 3, padding=1), nn.GELU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.head = nn.Sequential(nn.Linear(2 * CONTEXT * 64 + CONTEXT * 32, 256), nn.GELU(),
                                      nn.Linear(256, HORIZON * 32))

        def forward(self, batch):
            imgs = torch.cat([batch[keys.image_key("head")], batch[keys.image_key("wrist_left")]], 1)
            b, n = imgs.shape[:2]
            f = self.conv(imgs.flatten(0, 1)).view(b, n * 64)
            x = torch.cat([f, batch[keys.OBS_STATE].flatten(1)], 1)
            return self.head(x).view(b, HORIZON, 32)

    return SmallPolicy()


def bench_collect(root: Path, quick: bool) -> dict[str, Any]:
    """Collection frames/s with 1 and 2 workers (see the module docstring)."""
    episodes, steps = (2, 10) if quick else (4, 60)
    cfg = CollectConfig("PutInBowl", episodes, max_steps=steps)
    out: dict[str, Any] = {"collect_task": cfg.task, "collect_episodes": episodes,
                           "collect_max_steps": steps, "collect_image_size": cfg.image_size}
    for workers in (1, 2):
        res = collect(cfg, root / f"collect_w{workers}", workers=workers, progress=False)
        out[f"collect_w{workers}_frames_per_s"] = res.frames_per_s
        out[f"collect_w{workers}_frames_per_s_per_worker"] = res.frames_per_s / workers
    out["collect_frames"] = res.frames
    if not quick:
        full = CollectConfig("PutInBowl", episodes, max_steps=steps, depth=True, tracks=True)
        out["collect_w1_tracks_depth_frames_per_s"] = collect(
            full, root / "collect_full", progress=False).frames_per_s
    return out


@suite("data")
def bench_data(quick: bool) -> dict[str, Any]:
    """Writer frames/s, window-loader samples/s (0 and 2 workers), small-model step time,
    collection frames/s (1 and 2 workers)."""
    episodes, length = (3, 60) if quick else (12, 150)
    out: dict[str, Any] = {"episodes": episodes, "episode_length": length, "batch": BATCH,
                           "image_hw": [64, 64], "cameras": 2}
    with tempfile.TemporaryDirectory(prefix="wamlab-bench-data-") as tmp:
        root = Path(tmp) / "ds"
        out["writer_frames_per_s"] = synthetic_dataset(root, episodes, length)
        ds = WamDataset(root)
        windows = WindowDataset(ds, context=CONTEXT, horizon=HORIZON,
                                keys=[keys.image_key("head"), keys.image_key("wrist_left"),
                                      keys.OBS_STATE],
                                future={keys.image_key("wrist_left"): FUTURE})
        batch = None
        for workers in (0, 2):
            loader = DataLoader(windows, batch_size=BATCH, shuffle=True, num_workers=workers,
                                collate_fn=collate, generator=torch.Generator().manual_seed(0),
                                persistent_workers=workers > 0, drop_last=True)
            # epoch 1 (cold: parquet reads, every image decoded once), after its first batch
            it = iter(loader)
            batch = next(it)
            t0, got = time.perf_counter(), 0
            for b in it:
                got += len(b[keys.TASK])
            out[f"loader_w{workers}_cold_samples_per_s"] = got / (time.perf_counter() - t0)
            # epoch 2 (warm: decoded frames cached in each process)
            t0, got = time.perf_counter(), 0
            for b in loader:
                got += len(b[keys.TASK])
            out[f"loader_w{workers}_samples_per_s"] = got / (time.perf_counter() - t0)
            del it, loader

        torch.manual_seed(0)
        model = _policy()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step() -> None:
            pred = model(batch)
            loss = (pred - batch[keys.ACTION]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        reps = 3 if quick else 20
        t = timeit(step, repeats=reps, warmup=1)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            t1 = timeit(step, repeats=reps, warmup=1)
        finally:
            torch.set_num_threads(threads)
        out["torch_threads"] = threads
        out["model_step_ms"] = 1e3 * t["mean_s"]
        out["model_step_ms_1_thread"] = 1e3 * t1["mean_s"]
        out["model_samples_per_s"] = BATCH / min(t["mean_s"], t1["mean_s"])
        best = max(out["loader_w0_samples_per_s"], out["loader_w2_samples_per_s"])
        out["loader_keeps_model_fed"] = best / out["model_samples_per_s"]
        out["model_params"] = sum(p.numel() for p in model.parameters())
        out.update(bench_collect(Path(tmp), quick))
    return out
