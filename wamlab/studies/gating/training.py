"""The gating study's data (segmented demonstrations, checked, split into training and
held-out episodes per subtask) and the training of its methods (cached run folders with
their kept checkpoints, the held-out learning curve and the stop record)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys, prepare
from wamlab.cache import cached, cached_dataset, manifest, policy_module
from wamlab.checkpoint import CHECKPOINTS, best_checkpoint, latest_checkpoint
from wamlab.data.collect import read_collection
from wamlab.data.normalize import Normalizer
from wamlab.data.reader import WamDataset
from wamlab.data.windows import WindowDataset
from wamlab.encoders.registry import build_encoder, effective_preset
from wamlab.errors import ConfigError
from wamlab.io import load_json
from wamlab.models.rise.config import RISEConfig
from wamlab.parallel import run_jobs
from wamlab.policy import make_policy
from wamlab.rng import mix_seed
from wamlab.sim.tasks import get_task
from wamlab.studies.gating.config import GatingConfig
from wamlab.studies.gating.paper import HORIZONS, METHODS, SLUGS
from wamlab.train import SUMMARY, TrainConfig, train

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
    ``{"episodes", "per_subtask": {index: count}, "mean_length": {index: mean frames},
    "instructions": [...]}``.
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
    frames: dict[int, int] = {}
    lengths = [int(n) for n in ds.episode_lengths]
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
        frames[k] = frames.get(k, 0) + lengths[e]
        texts |= tasks
    return {"episodes": ds.num_episodes, "per_subtask": dict(sorted(per.items())),
            "mean_length": {k: frames[k] / per[k] for k in sorted(per)}, "instructions": sorted(texts)}


def episode_subtasks(root: str | os.PathLike) -> list[int]:
    """The subtask index of every episode of the segmented dataset ``root``, in episode order."""
    ds = WamDataset(root)
    return [int(np.asarray(ds.episode(e, [keys.SUBTASK_INDEX])[keys.SUBTASK_INDEX]).reshape(-1)[0])
            for e in range(ds.num_episodes)]


def split_demonstrations(cfg: GatingConfig, root: str | os.PathLike) -> tuple[list[int], list[int]]:
    """``(training episodes, held-out episodes)`` of ``root``, each sorted: of every subtask's
    episodes, ``cfg.val_fraction`` are held out (``wamlab.prepare.split_episodes``: at least
    one of two or more, drawn from ``(cfg.seed, subtask)``), so the held-out loss covers the
    four segments alike. ``cfg.val_fraction`` 0: every episode trains, none is held out."""
    subtasks = episode_subtasks(root)
    if not cfg.held_out:
        return list(range(len(subtasks))), []
    train_eps: list[int] = []
    val_eps: list[int] = []
    for k in sorted(set(subtasks)):
        mine = [e for e, s in enumerate(subtasks) if s == k]
        kept, held = prepare.split_episodes(len(mine), cfg.val_fraction, mix_seed(cfg.seed, k))
        train_eps += [mine[i] for i in kept]
        val_eps += [mine[i] for i in held]
    if not val_eps:
        raise ConfigError(f"GatingConfig.val_fraction={cfg.val_fraction}: no episode of {root} is held out "
                          f"(a subtask needs two or more episodes)")
    return sorted(train_eps), sorted(val_eps)


def training_data(root: str | os.PathLike, config, episodes: list[int] | None = None):
    """``(WindowDataset, Normalizer)`` for a policy config: current frame, ``chunk_size`` actions,
    of ``episodes`` (default all); quantile normalization of state and action from the whole
    dataset's statistics (saved with the checkpoint)."""
    ds = WamDataset(root)
    win = WindowDataset(ds, horizon=config.chunk_size,
                        keys=[keys.OBS_STATE] + [keys.image_key(c) for c in config.cameras], episodes=episodes)
    norm = Normalizer(ds.stats, {keys.ACTION: "quantile", keys.OBS_STATE: "quantile"})
    return win, norm


# ----------------------------------------------------------------------------------
# training


def policy_config(cfg: GatingConfig, method: str):
    overrides, _ = METHODS[method]
    values = {"warmup_steps": cfg.warmup_steps, "device": "cpu", **dict(cfg.policy_overrides), **overrides}
    return RISEConfig.from_preset(cfg.preset, **values)


def _train_config(cfg: GatingConfig):
    """The :class:`~wamlab.train.TrainConfig` of every method: cosine decay over the cap, a
    checkpoint every ``cfg.checkpoint_every`` steps (all kept), the held-out evaluation and
    plateau stop of ``cfg`` (active when a held-out set is passed: ``cfg.val_fraction > 0``)."""
    return TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, lr=cfg.lr,
                       warmup_steps=min(cfg.lr_warmup, cfg.train_steps - 1), schedule="cosine",
                       min_lr_ratio=0.1, seed=cfg.seed, log_every=max(1, min(25, cfg.train_steps)),
                       save_every=cfg.checkpoint_every, keep_checkpoints=0, eval_every=cfg.eval_every,
                       patience=cfg.patience, val_batches=cfg.val_batches, progress=False, device="cpu")


def train_identity(cfg: GatingConfig, method: str) -> dict[str, Any]:
    pcfg = policy_config(cfg, method)
    ident = {"data": cfg.collect_config().identity(),
             "episodes": 4 * cfg.episodes_per_subtask, "policy": pcfg.to_dict(),
             "train": _train_config(cfg).to_dict(), "normalizer": "quantile(action, state)"}
    if cfg.held_out:  # keyed only when set: the runs without a held-out split keep their key
        ident["held_out"] = {"fraction": cfg.val_fraction, "per_subtask": True, "seed": cfg.seed}
    if pcfg.vision == "semantic" and effective_preset(pcfg.encoder_preset) != pcfg.encoder_preset:
        ident["frozen_encoder"] = effective_preset(pcfg.encoder_preset)  # e.g. quick runs' test encoder
    return ident



def train_method(cfg: GatingConfig, method: str, root: str | os.PathLike | None = None) -> Path:
    """The trained run folder of ``method`` (cached): ``checkpoints/step_*`` every
    ``cfg.checkpoint_every`` steps and at the stop, with a held-out split also
    ``checkpoints/best_*`` (the lowest held-out loss) and ``training_summary.json`` (the
    learning curve, stop and best step, ``converged``). Trained on the training episodes of
    :func:`split_demonstrations`, evaluated on its held-out ones."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (have: {list(METHODS)})")

    def build(work: Path) -> dict[str, Any]:
        torch.set_num_threads(1)
        data_root = Path(root) if root is not None else dataset(cfg)
        assert_segmented(data_root)  # RISE learns from segmented demonstrations only
        pcfg = policy_config(cfg, method)
        train_eps, val_eps = split_demonstrations(cfg, data_root)
        win, norm = training_data(data_root, pcfg, train_eps)
        val = training_data(data_root, pcfg, val_eps)[0] if val_eps else None
        build_frozen_encoder(pcfg)
        policy = make_policy("rise", pcfg)
        res = train(policy, win, dataclasses.replace(_train_config(cfg), out_dir=str(work)), normalizer=norm,
                    val_dataset=val)
        return {**res.record(), "steps": res.step, "train_episodes": len(train_eps),
                "held_out_episodes": val_eps, "train_windows": len(win), "held_out_windows": len(val or [])}

    return cached(f"studies/gating/train/{SLUGS[method]}", train_identity(cfg, method), build,
                  code=[__name__, policy_module("rise")])


def _train_job(cfg: GatingConfig, method: str, root: str) -> str:
    return str(train_method(cfg, method, root))


def train_all(cfg: GatingConfig, root: str | os.PathLike) -> dict[str, Path]:
    """Every method trained (in ``cfg.workers`` processes when > 1)."""
    runs = run_jobs([(_train_job, (cfg, m, str(root))) for m in METHODS], workers=cfg.workers)
    return {m: Path(run) for m, run in zip(METHODS, runs)}


def training_history(run: str | os.PathLike) -> list[dict[str, Any]]:
    """The run's logged metric rows (``metrics.jsonl``)."""
    path = Path(run) / "metrics.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def tested_checkpoint(run: str | os.PathLike) -> str:
    """The checkpoint of ``run`` that Table I, the transitions, the specialisation and Fig. 7
    roll out: its best held-out-loss checkpoint (``best_*``), or its last step checkpoint
    when it has no held-out evaluation."""
    found = best_checkpoint(run) or latest_checkpoint(run)
    if found is None:
        raise FileNotFoundError(f"{run}: no checkpoint")
    return found.name


def kept_checkpoints(run: str | os.PathLike) -> list[str]:
    """The step checkpoints of ``run`` (``step_*``, oldest first): the points of Fig. 5."""
    folder = Path(run) / CHECKPOINTS
    names = [p.name for p in folder.iterdir() if p.is_dir() and p.name.startswith("step_")
             and p.name[5:].isdigit() and (p / "model.safetensors").is_file()]
    return sorted(names, key=lambda name: int(name[5:]))


def training_record(cfg: GatingConfig, run: str | os.PathLike) -> dict[str, Any]:
    """What the training of ``run`` reports: the step cap, the stop step, the best step and
    its held-out loss, the stop reason, ``converged`` (True: a plateau stop; False: the cap
    reached while still improving; None: no held-out evaluation), the learning curve
    (``{"step", "train_loss", "val_loss"}`` per evaluation), the tested and the kept
    checkpoints, the warm-up length, the training and held-out episodes, the held-out windows
    and how many of them each evaluation reads, and the training's wall time and speed."""
    result = dict(manifest(run).get("result") or {})
    summary = load_json(Path(run) / SUMMARY) if (Path(run) / SUMMARY).is_file() else {}
    stop_step = summary.get("stop_step", result.get("step", result.get("steps")))
    loop_s = result.get("loop_s")
    return {
        "step_cap": cfg.train_steps, "stop_step": stop_step, "best_step": summary.get("best_step"),
        "best_val_loss": summary.get("best_val_loss"), "stop_reason": summary.get("stop_reason"),
        "converged": summary.get("converged"), "tested_checkpoint": tested_checkpoint(run),
        "kept_checkpoints": kept_checkpoints(run), "warmup_steps": cfg.warmup_steps,
        "train_episodes": result.get("train_episodes"), "held_out_episodes": result.get("held_out_episodes"),
        "held_out_windows": result.get("held_out_windows"),
        "evaluated_windows": min(int(result.get("held_out_windows") or 0), cfg.val_batches * cfg.batch_size),
        "wall_s": result.get("wall_s"), "loop_s": loop_s,
        "steps_per_s": stop_step / loop_s if stop_step and loop_s else None,
        "curve": [dict(point) for point in summary.get("curve", [])],
    }


def build_frozen_encoder(policy_config) -> None:
    """The explicit build of the frozen ``semantic`` encoder a RISE policy of
    ``policy_config`` loads (trained and cached once if missing; RISE's constructor only
    loads it): before a policy is built or loaded from a checkpoint."""
    if policy_config.vision == "semantic":
        build_encoder("semantic", policy_config.encoder_preset, progress=False)
