"""FLOMO's data and training pipeline, cached: what the study notebooks call.

* :func:`collect_sources` -- collected datasets (``wamlab.cache.cached_dataset``) of the
  robot and human episodes of a :class:`DataConfig`, with point tracks (FLOMO §3.2) and
  the appearance randomisation of real video (textures, lighting, object colours).
* :func:`latent_windows` -- every flow window of those datasets as frozen-encoder latents
  (:mod:`~wamlab.models.flomo.data`), with one per-dataset percentile range for the flow
  RGB rendering (§3.3); cached as an artifact.
* :func:`action_normalizer` -- quantile normalization of the robot actions (2nd / 98th
  percentile, §3.5 "normalized via 2nd/98th percentile clipping"), outside the model.
* :func:`train_policy` -- one :func:`wamlab.train.train` run, cached by (config, data,
  stage) through ``wamlab.cache.cached`` (a second notebook run reuses the checkpoint;
  an interrupted one resumes from the checkpoints in the work folder). With held-out
  windows it trains to the training loop's held-out plateau (a step cap, an evaluation
  every ``eval_every`` steps, a stop after ``patience`` evaluations without improvement),
  records the learning curve, stop step, best step and convergence verdict, keeps a
  checkpoint every ``save_every`` steps and returns the best held-out checkpoint.
* :func:`train_two_stage` -- §3.6: mid-training on the mixture with per-source sampling
  weights (human video supervises flow only: its ``mask.action`` is False) and
  ``lambda_action = 0.1``, then fine-tuning on robot windows only with ``lambda_action = 1``
  (each stage to its own plateau when held-out windows are given).

The studies' numbers over training seeds carry a Student-t 95 % interval
(:func:`wamlab.metrics.seed_interval`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.cache import (
    DATASET_CODE,
    MANIFEST,
    STATS,
    cache_root,
    cached,
    cached_dataset,
    config_json,
    fresh_mode,
    is_cached,
    manifest,
)
from wamlab.checkpoint import CHECKPOINTS
from wamlab.data.collect import CollectConfig
from wamlab.data.normalize import Normalizer
from wamlab.encoders.registry import effective_preset, get_encoder
from wamlab.models.flomo.config import FUTURE_FLOW_LATENT, FlomoConfig
from wamlab.models.flomo.data import (
    LatentWindows,
    Repeat,
    WeightedStepSampler,
    build_latent_windows,
    raw_flow_windows,
)
from wamlab.models.flomo.model import FlomoPolicy
from wamlab.models.flomo.tokenize import FlowTokenizer
from wamlab.train import TrainConfig, best_checkpoint, latest_checkpoint, load_policy, train

__all__ = ["APPEARANCE", "DataConfig", "Source", "action_normalizer", "collect_sources",
           "kept_checkpoints", "latent_shape", "latent_windows", "load_trained", "train_policy",
           "train_two_stage"]

APPEARANCE = ("position", "object", "background", "camera")
"""Randomisation of the studies' data: textures, lighting and colours vary like real video."""


@dataclasses.dataclass(frozen=True)
class Source:
    """One dataset of the mixture: ``name`` is the sample's ``source`` (sampling weights)."""

    name: str
    task: str
    episodes: int
    embodiment: str = "robot"
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class DataConfig:
    sources: tuple[Source, ...]
    flow_frames: tuple[int, ...] = (5, 10, 15)
    cameras: tuple[str, ...] = ("head",)
    track_grid: int = 32
    randomize: tuple[str, ...] = APPEARANCE
    encoder_preset: str = "cpu"
    action_mode: str = "ee"
    image_size: int = 64


def _collect_config(cfg: DataConfig, src: Source):
    return CollectConfig(src.task, episodes=src.episodes, embodiment=src.embodiment, seed=src.seed,
                         tracks=True, track_grid=cfg.track_grid, randomize=cfg.randomize,
                         action_mode=cfg.action_mode, image_size=cfg.image_size)


def _finished_dataset(ccfg) -> Path | None:
    """The newest finished cached dataset collected with exactly these settings, whatever
    the sim/data code version it was keyed with (``wamlab.cache.cached_dataset`` keys by
    the source of all of ``wamlab.sim`` and ``wamlab.data``, so any edit there -- most of
    them unrelated to collection -- would otherwise re-collect every study's data)."""
    want = json.loads(config_json(ccfg))
    folder = cache_root() / "artifacts" / "datasets" / f"{ccfg.task}-{ccfg.embodiment}"
    found = []
    for m in folder.glob(f"*/{MANIFEST}") if folder.is_dir() else ():
        try:
            meta = json.loads(m.read_text())
        except (OSError, ValueError):
            continue
        if meta.get("config") == want and (m.parent / "data" / "meta" / "info.json").is_file():
            found.append((m.stat().st_mtime, m.parent / "data"))
    return max(found)[1] if found else None


def collect_sources(cfg: DataConfig, *, workers: int = 1, progress: bool = False,
                    reuse: bool = False) -> dict[Source, Path]:
    """Collected dataset folder of every source (``cached_dataset``; with ``reuse``, a
    finished dataset of identical settings from an older sim/data code version is reused)."""
    out = {}
    for s in cfg.sources:
        ccfg = _collect_config(cfg, s)
        kind = f"datasets/{ccfg.task}-{ccfg.embodiment}"
        old = _finished_dataset(ccfg) if reuse and not fresh_mode() and not is_cached(kind, ccfg, DATASET_CODE) else None
        if old is not None:
            STATS.hits.append(f"{kind}/{old.parent.name} (same settings, older sim/data code)")
            out[s] = old
        else:
            out[s] = cached_dataset(ccfg, workers=workers, progress=progress)
    return out


def latent_windows(cfg: DataConfig, *, workers: int = 1, progress: bool = False,
                   encoder: torch.nn.Module | None = None) -> tuple[LatentWindows, FlowTokenizer]:
    """All flow windows of the sources as latents, and the tokenizer (its percentile range)."""
    roots = collect_sources(cfg, workers=workers, progress=progress)

    def enc():
        if encoder is not None:
            return encoder
        return get_encoder("reconstruction", cfg.encoder_preset, train_if_missing=True, progress=False)

    def build(work: Path) -> dict[str, Any]:
        raws = [(s, raw_flow_windows(roots[s], flow_frames=cfg.flow_frames, cameras=cfg.cameras))
                for s in cfg.sources]
        flows = [r["flow"] for _, raw in raws for r in raw]
        valid = [r["flow_valid"] for _, raw in raws for r in raw]
        tok = FlowTokenizer.from_flows(flows, masks=valid, encoder=enc())
        w = build_latent_windows([(s.name, raw) for s, raw in raws], tok, cfg.cameras)
        w.save(work)
        return tok.state_dict()

    # `wamlab figures --quick` swaps the cpu encoders for the tiny test ones (WAMLAB_ENCODER_PRESET)
    key = {"data": cfg, "roots": sorted(p.parent.name for p in roots.values()),
           "encoder": effective_preset(cfg.encoder_preset) if encoder is None else "given"}
    path = cached("flomo/latent_windows", key, build, code=[__name__])
    st = manifest(path)["result"]
    return LatentWindows.load(path), FlowTokenizer(st["lo"], st["hi"], enc())


def latent_shape(windows: LatentWindows) -> dict[str, int]:
    """``latent_channels`` / ``latent_size`` of the windows' latents (config overrides)."""
    _, _, c, h, _ = windows.tensors[FUTURE_FLOW_LATENT].shape
    return {"latent_channels": int(c), "latent_size": int(h)}


def action_normalizer(windows: LatentWindows, q: tuple[float, float] = (0.02, 0.98), degenerate: float = 1e-6):
    """Quantile normalizer of ``action`` from the robot windows' valid steps (2nd / 98th).

    A dimension that is constant in these windows (range below ``degenerate``) gets the
    range ``centre +- 0.5`` instead of a vanishing one, so values it takes elsewhere (a
    hand that closes only in held-out episodes) stay of order one."""
    act = windows.tensors[keys.ACTION]
    keep = windows.tensors[keys.MASK_ACTION].bool()
    a = act[keep]
    pad = windows.tensors[keys.pad_key(keys.ACTION)][keep]
    vals = a[~pad].double().numpy()
    lo, hi = np.quantile(vals, q[0], axis=0), np.quantile(vals, q[1], axis=0)
    mid, half = (lo + hi) / 2, np.where(hi - lo < degenerate, 0.5, (hi - lo) / 2)
    lo, hi = mid - half, mid + half
    stats = {keys.ACTION: {"q_lo": lo.tolist(), "q_hi": hi.tolist()}}
    return Normalizer(stats, {keys.ACTION: "quantile"}, quantiles=("q_lo", "q_hi"))


def _subset_key(idx: Sequence[int]) -> str:
    return hashlib.sha256(",".join(map(str, idx)).encode()).hexdigest()[:16]


def kept_checkpoints(run_dir: str | Path) -> list[dict[str, Any]]:
    """The step checkpoints a training run kept (``{"step", "checkpoint"}``, by step; the
    checkpoint folder relative to ``run_dir``)."""
    root = Path(run_dir) / CHECKPOINTS
    found = []
    for path in root.iterdir() if root.is_dir() else ():
        name = path.name
        if name.startswith("step_") and name[5:].isdigit() and (path / "model.safetensors").is_file():
            found.append({"step": int(name[5:]), "checkpoint": str(path.relative_to(Path(run_dir)))})
    return sorted(found, key=lambda entry: entry["step"])


def train_policy(config: FlomoConfig, windows: LatentWindows, *, steps: int, seed: int, data_key: Mapping,
                 lr: float = 1e-3, batch_size: int = 32, weights: Mapping[str, float] | None = None,
                 init: FlomoPolicy | None = None, init_key: str | None = None, normalizer=None,
                 tag: str = "run", progress: bool = False, eval_fn=None, eval_every: int = 0,
                 val_windows: torch.utils.data.Dataset | None = None, patience: int | None = None,
                 min_delta: float = 0.01, save_every: int = 0) -> tuple[FlomoPolicy, dict[str, Any]]:
    """Train (or load the cached) policy; returns it with its run record.

    ``weights``: per-source sampling weights (else uniform over windows); ``init``: start
    from these weights (stage 2).

    Held-out evaluation, one of two kinds:

    * ``val_windows`` (with ``eval_every > 0``): the training loop's own (:func:`wamlab.train.train`):
      the held-out loss (the policy's training loss, fixed noise draws) on every window of
      ``val_windows`` every ``eval_every`` steps and at the cap, a stop after ``patience``
      evaluations without a ``min_delta`` relative improvement (None: no early stop),
      ``steps`` the step cap. A checkpoint every ``save_every`` steps is kept (0: only the
      last). The record gains ``training`` (``TrainResult.summary_dict()``: ``stop_step``,
      ``best_step``, ``best_val_loss``, ``max_steps``, ``stop_reason``, ``converged`` and the
      ``curve`` of ``{"step", "train_loss", "val_loss"}``), ``kept`` (:func:`kept_checkpoints`)
      and ``samples_per_s``; ``checkpoint`` and the returned policy are the best held-out
      checkpoint's. ``data_key`` must name the held-out split (it keys the cache).
    * ``eval_fn(policy) -> float`` every ``eval_every`` steps, the run going to ``steps``;
      its values are the record's ``curve`` (``{"step", "value"}``), ``checkpoint`` the last.
    """
    if val_windows is not None and eval_fn is not None:
        raise ValueError("train_policy: give val_windows (the training loop's plateau stop) or eval_fn, not both")
    plateau = val_windows is not None and eval_every > 0
    tcfg = dict(steps=steps, batch_size=batch_size, lr=lr, weight_decay=1e-6, betas=(0.95, 0.999),
                warmup_steps=min(50, steps // 10), schedule="cosine", grad_clip=1.0, seed=seed,
                log_every=max(1, min(50, steps)), progress=progress, device="cpu")
    if plateau:
        tcfg.update(eval_every=eval_every, val_batches=max(1, math.ceil(len(val_windows) / batch_size)),
                    patience=patience, min_delta=min_delta, save_every=save_every, keep_checkpoints=0)
    key = {"policy": config.to_dict(), "train": tcfg, "data": dict(data_key), "weights": dict(weights or {}),
           "init": init_key, "eval_every": eval_every, "tag": tag}
    if plateau:
        key["val_windows"] = len(val_windows)

    def build(work: Path) -> dict[str, Any]:
        torch.manual_seed(seed)
        policy = FlomoPolicy(config)
        if init is not None:
            policy.load_state_dict(init.state_dict())
        sampler = (WeightedStepSampler(windows.strings[keys.SOURCE], weights, seed=seed)
                   if weights else None)
        data = windows if len(windows) >= batch_size else Repeat(windows, batch_size)
        if plateau:
            cfg = TrainConfig(**{**tcfg, "out_dir": str(work / "train")})
            res = train(policy, data, cfg, normalizer=normalizer, sampler=sampler, resume=True,
                        val_dataset=val_windows)
            best = best_checkpoint(work / "train") or latest_checkpoint(work / "train")
            return {"checkpoint": str(best.relative_to(work)), "training": res.summary_dict(),
                    "kept": [{"step": k["step"], "checkpoint": f"train/{k['checkpoint']}"}
                             for k in kept_checkpoints(work / "train")],
                    "final": res.metrics, "wall_s": res.wall_s, "samples_per_s": res.samples_per_s}
        curve: list[dict[str, float]] = []
        done = 0
        chunk = eval_every if eval_fn is not None and eval_every else steps
        while done < steps:
            stop = min(steps, done + chunk)
            cfg = TrainConfig(**{**tcfg, "out_dir": str(work / "train"), "max_steps_per_run": stop - done})
            res = train(policy, data, cfg, normalizer=normalizer, sampler=sampler, resume=True)
            done = res.step
            if eval_fn is not None and eval_every:
                policy.eval()
                curve.append({"step": done, "value": float(eval_fn(policy))})
        last = latest_checkpoint(work / "train")
        return {"checkpoint": str(last.relative_to(work)), "curve": curve, "final": res.metrics,
                "wall_s": res.wall_s}

    path = cached(f"flomo/train/{tag}", key, build, code=[__name__])
    rec = manifest(path)["result"]
    policy, _ = load_policy(path / rec["checkpoint"], use_ema=False, device="cpu")
    policy.eval()
    return policy, {**rec, "key": path.name, "path": str(path / rec["checkpoint"]), "run_dir": str(path)}


def train_two_stage(config: FlomoConfig, windows: LatentWindows, *, mid_steps: int, ft_steps: int, seed: int,
                    data_key: Mapping, mid_weights: Mapping[str, float], ft_weights: Mapping[str, float],
                    normalizer=None, lr_mid: float = 1e-3, lr_ft: float = 5e-4, batch_size: int = 32,
                    progress: bool = False, val_windows: torch.utils.data.Dataset | None = None,
                    eval_every: int = 0, patience: int | None = None, min_delta: float = 0.01,
                    save_every: int = 0) -> tuple[FlomoPolicy, dict[str, Any]]:
    """§3.6: stage 1 on the mixture (``lambda_action`` of the config, paper 0.1), stage 2 on
    ``ft_weights`` sources (robot only) with ``lambda_action = 1`` (App. A.2 Table 2).

    With ``val_windows`` (and ``eval_every > 0``) each stage trains to its own held-out plateau
    (:func:`train_policy`; ``mid_steps`` / ``ft_steps`` are the caps) and stage 2 starts from
    stage 1's best held-out checkpoint."""
    held_out = dict(val_windows=val_windows, eval_every=eval_every, patience=patience, min_delta=min_delta,
                    save_every=save_every) if val_windows is not None else {}
    mid, rec1 = train_policy(config, windows, steps=mid_steps, seed=seed, data_key=data_key, lr=lr_mid,
                             batch_size=batch_size, weights=mid_weights, normalizer=normalizer, tag="mid",
                             progress=progress, **held_out)
    if ft_steps <= 0:
        return mid, {"mid": rec1}
    ft_cfg = config.replace(lambda_action=1.0)
    ft, rec2 = train_policy(ft_cfg, windows, steps=ft_steps, seed=seed, data_key=data_key, lr=lr_ft,
                            batch_size=batch_size, weights=ft_weights, init=mid, init_key=rec1["key"],
                            normalizer=normalizer, tag="ft", progress=progress, **held_out)
    return ft, {"mid": rec1, "ft": rec2}


def load_trained(path: str | Path) -> FlomoPolicy:
    policy, _ = load_policy(path, use_ema=False, device="cpu")
    return policy.eval()
