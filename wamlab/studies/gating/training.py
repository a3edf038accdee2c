"""The gating study's data (segmented demonstrations, checked) and the training of its
methods (cached checkpoints)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.cache import cached, cached_dataset, policy_module
from wamlab.data.collect import read_collection
from wamlab.data.normalize import Normalizer
from wamlab.data.reader import WamDataset
from wamlab.data.windows import WindowDataset
from wamlab.encoders.registry import build_encoder, effective_preset
from wamlab.models.rise.config import RISEConfig
from wamlab.policy import make_policy
from wamlab.sim.tasks import get_task
from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.paper import HORIZONS, METHODS, SLUGS
from wamlab.studies.gating.pool import process_pool
from wamlab.train import TrainConfig, train

# ----------------------------------------------------------------------------------
# data


def dataset(cfg: GatingConfig, progress: bool = False) -> Path:
    """The segmented dataset's root (collected once, cached), checked by :func:`assert_segmented`."""
    root = cached_dataset(cfg.collect_config(), workers=cfg.workers, progress=progress)
    assert_segmented(root)
    return root


def assert_segmented(root: str | os.PathLike) -> dict[str, Any]:
    """Raise AssertionError unless ``root`` holds segmented demonstrations only.

    Checks: ``meta/collection.json`` says ``segmented`` (or names a segment task); every
    episode has a single ``subtask_index`` and one instruction, that subtask's own (its
    ``subtask`` label), which is no long-horizon instruction of a RISE task. Returns
    ``{"episodes", "per_subtask": {index: count}, "instructions": [...]}``.
    """
    root = Path(root)
    meta = read_collection(root)
    settings = meta["settings"]
    spec = get_task(settings["task"])
    if not (settings.get("segmented") or spec.segment_of is not None):
        raise AssertionError(f"{root}: not a segmented collection (settings: task {settings['task']!r}, "
                             f"segmented={settings.get('segmented')}); RISE trains on segmented data only")
    long_texts = set()
    for name in HORIZONS.values():
        t = get_task(name)
        for obj in ("apple", "bottle", "cup", "can"):
            for goal in ("sink", "trash"):
                long_texts.add(t.instantiate({"object": obj, "goal": goal})[1])
    ds = WamDataset(root)
    per: dict[int, int] = {}
    texts = set()
    for e in range(ds.num_episodes):
        d = ds.episode(e, [keys.SUBTASK_INDEX, keys.SUBTASK, keys.TASK])
        idx = set(int(i) for i in np.asarray(d[keys.SUBTASK_INDEX]).reshape(-1))
        if len(idx) != 1:
            raise AssertionError(f"{root}: episode {e} spans subtasks {sorted(idx)}: a long-horizon demonstration")
        tasks = set(str(t) for t in d[keys.TASK])
        labels = set(str(t) for t in d[keys.SUBTASK])
        if len(tasks) != 1 or tasks != labels:
            raise AssertionError(f"{root}: episode {e} has instructions {sorted(tasks)} but subtask labels "
                                 f"{sorted(labels)}")
        if tasks & long_texts:
            raise AssertionError(f"{root}: episode {e} carries a long-horizon instruction {sorted(tasks)}")
        k = idx.pop()
        per[k] = per.get(k, 0) + 1
        texts |= tasks
    return {"episodes": ds.num_episodes, "per_subtask": dict(sorted(per.items())), "instructions": sorted(texts)}


def training_data(root: str | os.PathLike, config):
    """``(WindowDataset, Normalizer)`` for a policy config: current frame, ``chunk_size`` actions;
    quantile normalization of state and action (stats saved with the checkpoint)."""
    ds = WamDataset(root)
    win = WindowDataset(ds, horizon=config.chunk_size,
                        keys=[keys.OBS_STATE] + [keys.image_key(c) for c in config.cameras])
    norm = Normalizer(ds.stats, {keys.ACTION: "quantile", keys.OBS_STATE: "quantile"})
    return win, norm


# ----------------------------------------------------------------------------------
# training


def policy_config(cfg: GatingConfig, method: str):
    overrides, _ = METHODS[method]
    values = {"warmup_steps": cfg.warmup_steps, "device": "cpu", **dict(cfg.policy_overrides), **overrides}
    return RISEConfig.from_preset(cfg.preset, **values)


def _train_config(cfg: GatingConfig):
    return TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, lr=cfg.lr,
                       warmup_steps=min(cfg.lr_warmup, cfg.train_steps - 1), schedule="cosine",
                       min_lr_ratio=0.1, seed=cfg.seed, log_every=max(1, min(25, cfg.train_steps)),
                       save_every=max(1, cfg.train_steps // cfg.curve_points), progress=False, device="cpu")


def train_identity(cfg: GatingConfig, method: str) -> dict[str, Any]:
    pcfg = policy_config(cfg, method)
    ident = {"data": cfg.collect_config().identity(),
             "episodes": 4 * cfg.episodes_per_subtask, "policy": pcfg.to_dict(),
             "train": _train_config(cfg).to_dict(), "normalizer": "quantile(action, state)"}
    if pcfg.vision == "semantic" and effective_preset(pcfg.encoder_preset) != pcfg.encoder_preset:
        ident["frozen_encoder"] = effective_preset(pcfg.encoder_preset)  # e.g. quick runs' test encoder
    return ident


def train_method(cfg: GatingConfig, method: str, root: str | os.PathLike | None = None) -> Path:
    """The trained run folder of ``method`` (cached; ``checkpoints/step_*`` inside)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (have: {list(METHODS)})")

    def build(work: Path) -> dict[str, Any]:
        torch.set_num_threads(1)
        data_root = Path(root) if root is not None else dataset(cfg)
        assert_segmented(data_root)  # RISE learns from segmented demonstrations only
        pcfg = policy_config(cfg, method)
        win, norm = training_data(data_root, pcfg)
        build_frozen_encoder(pcfg)
        policy = make_policy("rise", pcfg)
        res = train(policy, win, dataclasses.replace(_train_config(cfg), out_dir=str(work)), normalizer=norm)
        return {"steps": res.step, "loop_s": res.loop_s, "metrics": res.metrics}

    return cached(f"studies/gating/train/{SLUGS[method]}", train_identity(cfg, method), build,
                  code=[__name__, policy_module("rise")])


def _train_job(cfg: GatingConfig, method: str, root: str) -> str:
    return str(train_method(cfg, method, root))


def train_all(cfg: GatingConfig, root: str | os.PathLike) -> dict[str, Path]:
    """Every method trained (in ``cfg.workers`` processes when > 1)."""
    if cfg.workers <= 1:
        return {m: train_method(cfg, m, root) for m in METHODS}
    with process_pool(cfg.workers) as pool:
        futures = {m: pool.submit(_train_job, cfg, m, str(root)) for m in METHODS}
        return {m: Path(f.result()) for m, f in futures.items()}


def training_history(run: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's logged metric rows (``metrics.jsonl``)."""
    path = Path(run) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def build_frozen_encoder(policy_config) -> None:
    """The explicit build of the frozen ``semantic`` encoder a RISE policy of
    ``policy_config`` loads (trained and cached once if missing; RISE's constructor only
    loads it): before a policy is built or loaded from a checkpoint."""
    if policy_config.vision == "semantic":
        build_encoder("semantic", policy_config.encoder_preset, progress=False)
