"""Frozen encoders by name: trained once on the simulator's frames, cached, loaded frozen.

Three encoders stand in for the frozen pretrained encoders of the papers:

=================  =======================================  ==============================
name               module / stands in for                   output of the frozen module
=================  =======================================  ==============================
``semantic``       ``semantic.SemanticEncoder``: DINO        ``forward(img) -> [B, 1+N, D]``
                   (Being-M0.7 §3.3 latent visual tokens)   (CLS first; cpu: N=64, D=96)
``reconstruction`` ``reconstruction.ConvAutoencoder``:      ``encode(img) -> [B, C, h, w]``,
                   Wan video VAE (FLOMO §3.3; video and     ``decode(z) -> [B, 3, S, S]``
                   RGB-rendered scene flow)                 (cpu: 16 x 8 x 8)
``geometry``       ``geometry.GeometryEncoder``: VGGT-Omega ``forward(img) -> [B, R, D]``
                   registers (LaST 1.0 §III-D)              (cpu: R=16, D=96)
=================  =======================================  ==============================

Images are ``[..., 3, H, W]``, uint8 or float in [0, 1] (``frames.to_float_images``).

API:

* ``get_encoder(name, preset="cpu") -> nn.Module``: the encoder in eval mode with
  ``requires_grad`` False on every parameter (:func:`freeze`), loaded from the cache. It
  never trains: a missing checkpoint raises :class:`EncoderNotTrainedError`, which names
  the command that builds it (:func:`build_command`). Model constructors and their lazy
  encoder lookups call it this way. The stand-ins have no dropout and no batch norm, so a parent
  model's ``.train()`` (which flips the mode flag of its children) does not change their
  outputs.
* ``build_encoder(name, preset="cpu") -> Path | None``: the explicit build step of a
  pipeline (``wamlab train``'s prepare step, the studies, benchmarks): trains and caches
  the encoder when it is missing (:func:`train_encoder`), retrains a checkpoint that
  ``wamlab figures --fresh`` marked stale, and loads nothing.
  ``get_encoder(name, preset, train_if_missing=True)`` is the build followed by the load.
* ``train_encoder(name, preset="cpu", steps=None, resume=True, ...) -> TrainResult``:
  collects (or loads) the preset's frame corpus (``frames.collect_frames``) and trains the
  encoder's objective (:mod:`wamlab.encoders.objective`: ``semantic.DinoObjective``,
  ``reconstruction.AutoencoderObjective``, ``geometry.GeometryObjective``) with the one
  training loop, :func:`wamlab.train.train` (its optimiser, schedule, gradient clipping,
  data order, RNG handling and tqdm bar), in the run folder ``<key>.partial/`` beside the
  final checkpoint: the loop's ``metrics.jsonl`` and its resumable checkpoints
  (``checkpoints/step_*``, every ``checkpoint_every`` steps and at the end; only the newest
  is kept) hold everything a resume needs (weights, EMA teacher and DINO center, which
  are parameters and buffers of the objective, optimiser, RNG states). An interrupted
  run resumes from the newest of them, bit for bit on CPU. After training, the
  objective's ``finalize`` runs, the final checkpoint is written atomically (temp folder,
  then rename) and the run folder is removed. Frames of the preset's ``holdout_seeds``
  episodes are kept out of training and give the ``eval_*`` metrics. A process that
  finds another one training the same key waits for it and loads its result.
* ``cache_key(name, preset, overrides, corpus)``: the first 16 hex digits of SHA-256 over
  the encoder config (model *and* training hyper-parameters, after ``overrides``), the
  corpus key (``frames.corpus_key``: its config and code version, or the hash of the
  arrays of a corpus made with ``FrameCorpus.from_arrays``), the held-out seeds, the
  encoder module's ``VERSION``, :data:`REGISTRY_VERSION` and ``wamlab.__version__``.
  Checkpoints live in ``<wamlab cache dir>/encoders/<name>/<preset>-<key>/``
  (``wamlab.io.save_checkpoint`` layout: ``model.safetensors``, ``config.json``,
  ``extra.json`` with wall time, final losses and the loss history).

Presets: ``"cpu"`` (sized so each encoder trains in about 5 minutes on 2 busy CPU cores,
on a corpus of 6 tasks x 12 seeds, two of them held out), ``"paper"`` (paper-sized models: ViT-S/14 at 224 px,
a 256-px f16c16 autoencoder, a ViT-S register model; needs a GPU and a larger corpus)
and ``"test"`` (tiny, for unit tests).

**Which encoder a trained policy reads.** A policy trained on a frozen encoder's features must
be run with the same encoder, yet the encoder's cache key follows the code (a change to its
training gives a new key and a new encoder). A policy names the frozen encoders it reads
(``Policy.frozen_encoders()``); its training checkpoints store the cache folder of each as
the process that trained it loads them (``extra.json``, ``"frozen_encoders"``: ``"<name>/<preset>"
-> "<preset>-<key>"``; the features it trained on are keyed by the same encoder), and loading
the checkpoint pins them (:func:`pin_encoders`): from then on ``get_encoder(name, preset)`` in
this process (and this cache) loads the recorded folder, whatever key the current code
would build. A
recorded folder missing from the cache is a one-line error naming it and the current key;
two checkpoints that pin different encoders into one process are refused.

**Plugging in real weights** (never downloaded -- pass files you already have):

* ``get_encoder(name, weights=PATH)`` or the environment variable
  ``WAMLAB_SEMANTIC_WEIGHTS`` / ``WAMLAB_RECONSTRUCTION_WEIGHTS`` /
  ``WAMLAB_GEOMETRY_WEIGHTS`` loads ``PATH`` instead of the stand-in (frozen as well).
* ``PATH`` may be a wamlab encoder checkpoint folder (what :func:`train_encoder` writes),
  or anything a registered loader understands. Built in: a Hugging Face **DINOv2**
  folder (``config.json`` with ``model_type`` ``dinov2``, e.g. a local copy of
  facebook/dinov2-small) for ``semantic``, read with ``local_files_only`` and wrapped by
  ``semantic.HFDinoV2Encoder`` (same interface, 224 px, tokens ``[B, 1 + 256, 384]``).
* For the **Wan VAE** or **VGGT**, register a loader that builds the model from your
  local files and returns a module with the interface in the table above::

      from wamlab.encoders import registry

      def load_wan_vae(path, device):
          from diffusers import AutoencoderKLWan          # your own install
          vae = AutoencoderKLWan.from_pretrained(path, local_files_only=True).to(device)
          return MyWanAdapter(vae)   # encode(img)->[B,C,h,w], decode(z)->[B,3,H,W] in [0,1]

      registry.register_weights_loader("reconstruction", load_wan_vae)
      vae = registry.get_encoder("reconstruction", weights="/data/wan2.2-vae")

  Loaders are tried newest first; a loader returns ``None`` for a path it does not
  recognise, so several can coexist.

Command line (no ``wamlab`` sub-command needed)::

    python -m wamlab.encoders.registry train NAME|all [--preset cpu] [--steps N] [--no-resume]
    python -m wamlab.encoders.registry info NAME|all [--preset cpu]
    python -m wamlab.encoders.registry collect [--preset cpu]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import random
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np
import torch
from torch import nn

import wamlab
from wamlab.cache import is_stale
from wamlab.checkpoint import load_checkpoint, save_checkpoint
from wamlab.encoders import frames as _frames
from wamlab.encoders import geometry as _geometry
from wamlab.encoders import reconstruction as _reconstruction
from wamlab.encoders import semantic as _semantic
from wamlab.encoders.frames import FrameCorpus, FrameCorpusConfig, collect_frames, corpus_key
from wamlab.errors import WamlabError
from wamlab.io import load_json, save_json
from wamlab.lock import OutputLock
from wamlab.policy import resolve_device
from wamlab.runlog import METRICS_JSONL
from wamlab.sim.assets import cache_dir

__all__ = [
    "CORPUS_PRESETS",
    "ENCODERS",
    "REGISTRY_VERSION",
    "EncoderNotTrainedError",
    "TrainResult",
    "build_command",
    "build_encoder",
    "cache_key",
    "checkpoint_path",
    "encoder_config",
    "encoder_identity",
    "encoder_info",
    "freeze",
    "get_encoder",
    "load_encoder_checkpoint",
    "load_weights",
    "encoder_record",
    "main",
    "pin_encoders",
    "register_weights_loader",
    "train_encoder",
]

_PINNED: dict[tuple[str, str], str] = {}  # (encoder folder of a cache, preset) -> the folder get_encoder loads

REGISTRY_VERSION = "2"
"""Part of every encoder cache key: bump when :func:`train_encoder` trains differently (the
objectives' mapping onto :func:`wamlab.train.train`, the corpus split, the finalisation)."""


@dataclass(frozen=True)
class _Spec:
    name: str
    module: ModuleType
    config_cls: type
    model_cls: type
    objective_cls: type
    stands_in_for: str


ENCODERS: dict[str, _Spec] = {
    "semantic": _Spec("semantic", _semantic, _semantic.SemanticConfig, _semantic.SemanticEncoder,
                      _semantic.DinoObjective, "DINO (Being-M0.7 latent visual tokens)"),
    "reconstruction": _Spec("reconstruction", _reconstruction, _reconstruction.ReconstructionConfig,
                            _reconstruction.ConvAutoencoder, _reconstruction.AutoencoderObjective,
                            "Wan 2.2 video VAE (FLOMO video + scene-flow latents)"),
    "geometry": _Spec("geometry", _geometry, _geometry.GeometryConfig, _geometry.GeometryEncoder,
                      _geometry.GeometryObjective, "VGGT-Omega register tokens (LaST geometry latents)"),
}  # fmt: skip

# (corpus config, held-out seeds) per preset
CORPUS_PRESETS: dict[str, tuple[FrameCorpusConfig, tuple[int, ...]]] = {
    # 12 seeds (= 12 colour / texture / lighting draws) x 6 tasks, 60 steps each; 10, 11 held out
    "cpu": (
        FrameCorpusConfig(seeds=tuple(range(12)), max_steps=60, stride=3, flow_every=30),
        (10, 11),
    ),
    "paper": (
        FrameCorpusConfig(
            tasks=(
                "MovePick",
                "PickMovePlace",
                "MovePickMovePlace",
                "BoxStowing",
                "BoxTransport",
                "ObjectSorting",
                "PutInBowl",
                "CloseCabinet",
                "PushToMark",
            ),
            seeds=tuple(range(40)),
            randomize=("position", "object", "background", "camera", "distractors"),
            image_size=256,
            max_steps=900,
            stride=2,
            flow_every=32,
        ),  # fmt: skip
        (38, 39),
    ),
    "test": (
        FrameCorpusConfig(tasks=("PutInBowl",), seeds=(0, 1), image_size=32, max_steps=6, stride=3),
        (1,),
    ),
}

ENV_WEIGHTS = {name: f"WAMLAB_{name.upper()}_WEIGHTS" for name in ENCODERS}


class EncoderNotTrainedError(WamlabError, FileNotFoundError):
    """No cached checkpoint for this encoder / preset / config, and training was not asked for
    (``get_encoder(..., train_if_missing=True)``); the message names the command that builds it."""


def build_command(name: str, preset: str = "cpu") -> str:
    """The shell command that trains and caches encoder ``name`` of ``preset``
    (``wamlab encoders build``: :func:`build_encoder`)."""
    return f"wamlab encoders build {name} --preset {preset}"


@dataclass
class TrainResult:
    """What :func:`train_encoder` returns: the frozen encoder, its checkpoint and the run's info."""

    encoder: nn.Module
    path: Path
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- configs and keys


def _spec(name: str) -> _Spec:
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {name!r}; known: {sorted(ENCODERS)}")
    return ENCODERS[name]


def encoder_config(name: str, preset: str = "cpu", overrides: dict | None = None):
    """The preset's config dataclass with ``overrides`` (field -> value) applied."""
    spec = _spec(name)
    presets = spec.module.PRESETS
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r} for {name}; known: {sorted(presets)}")
    cfg = presets[preset]
    if overrides:
        fields = {f.name for f in dataclasses.fields(cfg)}
        bad = sorted(set(overrides) - fields)
        if bad:
            raise ValueError(f"{name}: unknown config fields {bad}; known: {sorted(fields)}")
        cfg = dataclasses.replace(cfg, **overrides)
    return cfg


def _corpus_id(
    preset: str, corpus: FrameCorpus | FrameCorpusConfig | None
) -> tuple[str, tuple[int, ...]]:
    cfg, holdout = CORPUS_PRESETS.get(preset, CORPUS_PRESETS["cpu"])
    if corpus is None:
        return corpus_key(cfg), holdout
    if isinstance(corpus, FrameCorpusConfig):
        return corpus_key(corpus), tuple(
            s for s in holdout if s in corpus.seeds and len(corpus.seeds) > 1
        )
    if isinstance(corpus, FrameCorpus):
        seeds = set(corpus.seed.tolist())
        return corpus.key, tuple(s for s in holdout if s in seeds and len(seeds) > 1)
    raise TypeError(
        f"corpus must be a FrameCorpus, a FrameCorpusConfig or None, got {type(corpus).__name__}"
    )


def cache_key(
    name: str,
    preset: str = "cpu",
    overrides: dict | None = None,
    corpus: FrameCorpus | FrameCorpusConfig | None = None,
) -> str:
    """Cache key of an encoder checkpoint (see the module docstring); collects nothing."""
    spec = _spec(name)
    cfg = encoder_config(name, preset, overrides)
    cid, holdout = _corpus_id(preset, corpus)
    payload = {
        "name": name, "config": dataclasses.asdict(cfg), "corpus": cid, "holdout": list(holdout),
        "encoder_version": spec.module.VERSION, "registry": REGISTRY_VERSION, "wamlab": wamlab.__version__,
    }  # fmt: skip
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[
        :16
    ]


def checkpoint_path(
    name: str,
    preset: str = "cpu",
    overrides: dict | None = None,
    corpus: FrameCorpus | FrameCorpusConfig | None = None,
) -> Path:
    """``<cache dir>/encoders/<name>/<preset>-<key>`` (a checkpoint directory)."""
    return (
        cache_dir() / "encoders" / name / f"{preset}-{cache_key(name, preset, overrides, corpus)}"
    )


def _partial_path(path: Path) -> Path:
    """The run folder of the training of checkpoint ``path`` (removed once it is written)."""
    return path.with_name(path.name + ".partial")


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


# ----------------------------------------------------------------------------- freezing and loading


def freeze(module: nn.Module) -> nn.Module:
    """Eval mode and ``requires_grad_(False)`` on every parameter; returns ``module``."""
    module.eval()
    module.requires_grad_(False)
    return module


def _config_from_dict(cls: type, d: dict):
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return cls(**kw)


def load_encoder_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> nn.Module:
    """Rebuild a stand-in encoder from a checkpoint folder written by :func:`train_encoder`
    (frozen). ``CheckpointNotFoundError`` / ``CorruptFileError`` from ``wamlab.io``."""
    tensors, config, _extra = load_checkpoint(path, device=device)
    spec = _spec(config.get("encoder", ""))
    cfg = _config_from_dict(spec.config_cls, config["config"])
    model = spec.model_cls(cfg).to(device)
    model.load_state_dict(tensors)
    return freeze(model)


def _is_wamlab_checkpoint(path: Path) -> bool:
    cfg = path / "config.json"
    if not cfg.is_file():
        return False
    try:
        return "encoder" in json.loads(cfg.read_text()) and (path / "model.safetensors").is_file()
    except (OSError, ValueError):
        return False


def _hf_dinov2_loader(path: Path, device) -> nn.Module | None:
    """Built-in ``semantic`` loader: a local Hugging Face DINOv2 folder."""
    cfg = path / "config.json"
    if not (path.is_dir() and cfg.is_file()):
        return None
    try:
        model_type = json.loads(cfg.read_text()).get("model_type", "")
    except (OSError, ValueError):
        return None
    if not str(model_type).startswith("dinov2"):
        return None
    return _semantic.HFDinoV2Encoder.from_local(path).to(device)


_LOADERS: dict[str, list[Callable]] = {name: [] for name in ENCODERS}
_LOADERS["semantic"].append(_hf_dinov2_loader)


def register_weights_loader(
    name: str, loader: Callable[[Path, str | torch.device], nn.Module | None]
) -> None:
    """Add ``loader(path, device) -> module | None`` for encoder ``name`` (tried before the
    ones registered earlier; ``None`` = "not mine"). The module must have the interface of
    that encoder (see the module docstring); it is frozen after loading."""
    _spec(name)
    if not callable(loader):
        raise TypeError("loader must be callable (path, device) -> nn.Module | None")
    _LOADERS[name].insert(0, loader)


def load_weights(
    name: str, path: str | os.PathLike, device: str | torch.device = "cpu"
) -> nn.Module:
    """Load user-supplied weights for ``name`` from a local ``path`` (frozen); never downloads."""
    _spec(name)
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"{name} weights not found at {p} (wamlab never downloads weights)")
    if p.is_dir() and _is_wamlab_checkpoint(p):
        return load_encoder_checkpoint(p, device)
    for loader in _LOADERS[name]:
        module = loader(p, device)
        if module is not None:
            return freeze(module)
    raise ValueError(
        f"no loader recognises {p} as {name} weights: pass a wamlab encoder checkpoint or register "
        f"one with wamlab.encoders.registry.register_weights_loader({name!r}, loader)"
    )


# ----------------------------------------------------------------------------- training


def _resolve_corpus(preset: str, corpus, progress: bool) -> FrameCorpus:
    if corpus is None:
        corpus = CORPUS_PRESETS.get(preset, CORPUS_PRESETS["cpu"])[0]
    if isinstance(corpus, FrameCorpusConfig):
        return collect_frames(corpus, progress=progress)
    if isinstance(corpus, FrameCorpus):
        return corpus
    raise TypeError(
        f"corpus must be a FrameCorpus, a FrameCorpusConfig or None, got {type(corpus).__name__}"
    )


WALL_FILE = "train_wall.json"
"""In the run folder: the wall seconds of the training calls so far."""

_FINAL_TRAIN_STEPS = 50
"""``final_train`` averages the metric rows of the last this many steps."""

_ROW_BOOKKEEPING = ("step", "epoch", "samples_per_s")


def _metric_rows(run: Path) -> list[dict]:
    """The loop's metric rows of a run folder (every call's, up to its last step)."""
    rows = []
    metrics_file = run / METRICS_JSONL
    if metrics_file.is_file():
        for line in metrics_file.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):  # a partial last line from a kill
                rows.append(json.loads(line))
    return rows


def _final_train(rows: list[dict]) -> dict[str, float]:
    """The mean of every metric over the rows of the last ``_FINAL_TRAIN_STEPS`` steps."""
    if not rows:
        return {}
    recent = [r for r in rows if r["step"] > rows[-1]["step"] - _FINAL_TRAIN_STEPS]
    names = [k for k in recent[-1] if k not in _ROW_BOOKKEEPING]
    return {k: sum(r[k] for r in recent if k in r) / sum(k in r for r in recent) for k in names}


def train_encoder(
    name: str,
    preset: str = "cpu",
    *,
    steps: int | None = None,
    overrides: dict | None = None,
    corpus: FrameCorpus | FrameCorpusConfig | None = None,
    resume: bool = True,
    force: bool = False,
    progress: bool = True,
    device: str | torch.device | None = None,
    checkpoint_every: int = 100,
    log_every: int = 10,
) -> TrainResult:
    """Train encoder ``name`` with ``preset`` (see the module docstring) and cache it.

    Args:
        steps: optimiser steps (overrides the preset's ``steps``; part of the cache key).
        overrides: config fields to change (part of the cache key).
        corpus: a ``FrameCorpus``, a ``FrameCorpusConfig`` to collect, or None for the
            preset's corpus (``CORPUS_PRESETS``).
        resume: continue from the newest checkpoint in the run folder of the same key if
            there is one (False: discard the run folder and start over).
        force: retrain even if a final checkpoint exists (else it is loaded and returned).
        device: default CUDA if available, else CPU.
        checkpoint_every: steps between the run folder's checkpoints (0: only at the end).
        log_every: steps averaged into one metric row (one entry of the saved history).

    The caller's global RNG streams are left as they were (the loop seeds its own).
    """
    spec = _spec(name)
    overrides = dict(overrides or {})
    if steps is not None:
        overrides["steps"] = int(steps)
    cfg = encoder_config(name, preset, overrides)
    path = checkpoint_path(name, preset, overrides, corpus)
    if (path / "model.safetensors").is_file() and not force:
        return _load_result(path, device)
    with OutputLock(path.parent, what="wamlab encoders build", wait=True, lock_file=_lock_path(path)):
        if (path / "model.safetensors").is_file() and not force:  # built while this process waited
            return _load_result(path, device)
        device = str(device or resolve_device(None))
        # the loop seeds torch's generators, the CUDA ones included: keep the caller's
        cuda = list(range(torch.cuda.device_count())) if torch.device(device).type == "cuda" else []
        with _caller_rng_kept(), torch.random.fork_rng(devices=cuda):
            return _train_locked(spec, cfg, preset, path, corpus, resume=resume, progress=progress,
                                 device=device, checkpoint_every=checkpoint_every, log_every=log_every)


def _load_result(path: Path, device: str | torch.device | None) -> TrainResult:
    _, _, extra = load_checkpoint(path)
    return TrainResult(load_encoder_checkpoint(path, device or "cpu"), path, extra)


def _train_locked(spec: _Spec, cfg, preset: str, path: Path, corpus, *, resume: bool, progress: bool,
                  device: str, checkpoint_every: int, log_every: int) -> TrainResult:
    """:func:`train_encoder` once it holds the build lock of ``path``."""
    corpus_obj = _resolve_corpus(preset, corpus, progress)
    _, holdout = _corpus_id(preset, corpus_obj if corpus is not None else None)
    train_c, eval_c = corpus_obj.split_by_seed(holdout) if holdout else (corpus_obj, None)
    if len(train_c) == 0:
        raise ValueError(f"{spec.name}: no training frames left after holding out seeds {holdout}")
    objective = spec.objective_cls(cfg)
    data = objective.corpus_tensors(train_c, cfg)
    eval_data = objective.corpus_tensors(eval_c, cfg) if eval_c is not None and len(eval_c) else None
    run = _partial_path(path)
    if not resume and run.exists():
        shutil.rmtree(run)
    run.mkdir(parents=True, exist_ok=True)
    wall_file = run / WALL_FILE
    prev_wall = float(load_json(wall_file)["wall_s"]) if wall_file.is_file() else 0.0
    t0 = time.perf_counter()
    try:
        result = objective.fit(data, out_dir=str(run), device=device, progress=progress, log_every=log_every,
                               save_every=checkpoint_every, keep_checkpoints=1)
    finally:
        save_json(wall_file, {"wall_s": prev_wall + time.perf_counter() - t0})
    train_wall = prev_wall + time.perf_counter() - t0
    history = _metric_rows(run)
    final = objective.finalize(data, eval_data)
    config_dict = {"encoder": spec.name, "preset": preset, "config": dataclasses.asdict(cfg),
                   "key": path.name, "stands_in_for": spec.stands_in_for}  # fmt: skip
    extra = {
        "steps": cfg.steps, "wall_s": train_wall, "resumed_from": result.start_step, "device": device,
        "final_train": _final_train(history), "final": final, "history": history,
        "corpus": corpus_obj.key, "train_frames": len(train_c),
        "eval_frames": 0 if eval_c is None else len(eval_c), "holdout_seeds": list(holdout),
    }  # fmt: skip
    save_checkpoint(path, objective.encoder.state_dict(), config_dict, extra)
    shutil.rmtree(run, ignore_errors=True)
    return TrainResult(freeze(objective.encoder), path, extra)


# ----------------------------------------------------------------------------- get


@contextlib.contextmanager
def _caller_rng_kept():
    """Keep the caller's global RNG streams (torch, numpy, random) as they were: training an
    encoder on a cache miss must not change what the caller draws next (e.g. the initial
    weights of the model being built), so a run is the same with or without a warm cache."""
    py_state, np_state = random.getstate(), np.random.get_state()  # noqa: NPY002 - the legacy global stream is what callers use
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)  # noqa: NPY002


ENV_PRESET = "WAMLAB_ENCODER_PRESET"
"""If set (``wamlab figures --quick`` sets it to ``"test"``), requests for the ``"cpu"``
preset get this preset instead: quick runs and CI then never train the cpu encoders."""


def effective_preset(preset: str) -> str:
    """``preset``, or ``$WAMLAB_ENCODER_PRESET`` when ``preset`` is ``"cpu"`` and it is set."""
    override = os.environ.get(ENV_PRESET, "").strip()
    if override and preset == "cpu":
        if override not in CORPUS_PRESETS:
            raise ValueError(f"{ENV_PRESET}={override!r} is not an encoder preset "
                             f"(have: {', '.join(CORPUS_PRESETS)})")
        return override
    return preset


def encoder_identity(name: str, preset: str = "cpu", *, weights: str | os.PathLike | None = None) -> dict:
    """What decides the outputs of ``get_encoder(name, preset, weights=weights)`` in this
    process, for cache keys of what an encoder computes: ``{"name", "weights"}`` (the
    resolved path) when user weights are given or set in ``$WAMLAB_<NAME>_WEIGHTS``, else
    ``{"name", "preset", "key"}`` with the effective preset (:func:`effective_preset`) and
    the key of the checkpoint it loads (the pinned one, :func:`pin_encoders`, else the
    current code's :func:`cache_key`). Loads and trains nothing."""
    _spec(name)
    weights = weights or os.environ.get(ENV_WEIGHTS[name]) or None
    if weights:
        return {"name": name, "weights": str(Path(weights).expanduser().resolve())}
    used = effective_preset(preset)
    return {"name": name, "preset": used, "key": _folder(name, used).split("-", 1)[1]}


def _folder(name: str, preset: str) -> str:
    """The cache folder ``get_encoder(name, preset)`` loads in this process: the pinned one
    (:func:`pin_encoders`), else the one of the current code's key."""
    return _PINNED.get(_pin_key(name, preset)) or checkpoint_path(name, preset).name


def build_encoder(
    name: str,
    preset: str = "cpu",
    *,
    weights: str | os.PathLike | None = None,
    overrides: dict | None = None,
    corpus: FrameCorpus | FrameCorpusConfig | None = None,
    progress: bool = True,
) -> Path | None:
    """The explicit build step of a pipeline: train and cache encoder ``name`` of ``preset``
    unless its checkpoint is already there, and return the checkpoint folder.

    A checkpoint that ``wamlab figures --fresh`` marked stale is retrained. ``None`` when
    user weights (``weights`` or ``$WAMLAB_<NAME>_WEIGHTS``) replace the stand-in: nothing to
    build. Loads nothing; :func:`get_encoder` loads what this built.
    """
    _spec(name)
    if weights or os.environ.get(ENV_WEIGHTS[name]):
        return None
    preset = effective_preset(preset)
    path = checkpoint_path(name, preset, overrides, corpus)
    model_file = path / "model.safetensors"
    if model_file.is_file() and not is_stale(model_file):
        return path
    rebuild = {"resume": False, "force": True} if model_file.is_file() else {}
    # a build may be asked for from inside inference code (torch.inference_mode / no_grad):
    # training needs autograd whatever the caller's mode, and leaves the caller's RNG alone
    with torch.inference_mode(False), torch.enable_grad(), _caller_rng_kept():
        train_encoder(name, preset, overrides=overrides, corpus=corpus, progress=progress, **rebuild)
    return path


def get_encoder(
    name: str,
    preset: str = "cpu",
    *,
    train_if_missing: bool = False,
    weights: str | os.PathLike | None = None,
    overrides: dict | None = None,
    corpus: FrameCorpus | FrameCorpusConfig | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> nn.Module:
    """The frozen encoder ``name`` (eval mode, no gradients); see the module docstring.

    Order: ``weights`` (or ``$WAMLAB_<NAME>_WEIGHTS``) if given; else the cached
    checkpoint of (preset, overrides, corpus). A missing checkpoint raises
    :class:`EncoderNotTrainedError` naming :func:`build_command`, unless
    ``train_if_missing`` asks for :func:`build_encoder` first.
    """
    _spec(name)
    weights = weights or os.environ.get(ENV_WEIGHTS[name]) or None
    if weights:
        return load_weights(name, weights, device)
    plain = not overrides and corpus is None  # the preset's own encoder: the one a record names
    pin = _pin_key(name, effective_preset(preset)) if plain else None
    if pin in _PINNED:
        path = Path(pin[0]) / _PINNED[pin]
    elif train_if_missing:
        path = build_encoder(name, preset, overrides=overrides, corpus=corpus, progress=progress)
    else:
        preset = effective_preset(preset)
        path = checkpoint_path(name, preset, overrides, corpus)
        if not (path / "model.safetensors").is_file():
            custom = " with these overrides / this corpus" if overrides or corpus is not None else ""
            raise EncoderNotTrainedError(
                f"the frozen {name} encoder (preset {preset!r}{custom}) is not built yet; build it with "
                f"`{build_command(name, preset)}` or wamlab.encoders.registry.build_encoder({name!r}, "
                f"{preset!r}) (looked for {path})"
            )
    with _caller_rng_kept():  # building the module draws initial weights: not from the caller's
        return load_encoder_checkpoint(path, device)


def encoder_record(encoders) -> dict[str, str]:
    """``{"<name>/<preset>": "<preset>-<key>"}`` for the ``(name, preset)`` pairs that are built
    in this cache: the cache folder :func:`get_encoder` loads for each (pinned, or the current
    code's; what a training checkpoint records; an encoder not built here made none of the
    features a policy trained on)."""
    out = {}
    for name, preset in encoders:
        preset = effective_preset(preset)
        folder = _folder(name, preset)
        if (checkpoint_path(name, preset).parent / folder / "model.safetensors").is_file():
            out[f"{name}/{preset}"] = folder
    return out


def pin_encoders(record: dict[str, str], where: str = "checkpoint") -> None:
    """Make :func:`get_encoder` load the encoders of ``record`` (a checkpoint's
    ``frozen_encoders``) in this process. Raises :class:`EncoderNotTrainedError` naming
    ``where`` when a recorded encoder is not in the cache, and ``ValueError`` when another
    encoder of the same name and preset is pinned already."""
    for slot, folder in record.items():
        name, _, preset = str(slot).partition("/")
        _spec(name)
        current = checkpoint_path(name, preset)
        path = current.parent / str(folder)
        if not (path / "model.safetensors").is_file():
            raise EncoderNotTrainedError(
                f"{where}: trained on the frozen {name} encoder {folder}, which is not in the cache ({path}); "
                f"this code builds {current.name}: retrain the policy, or bring that encoder folder back")
        pin = _pin_key(name, preset)
        if _PINNED.get(pin, folder) != folder:
            raise ValueError(f"{where}: needs the frozen {name} encoder {folder}, but this process already "
                             f"runs {_PINNED[pin]} for another checkpoint: load them in separate processes")
        _PINNED[pin] = str(folder)


def _pin_key(name: str, preset: str) -> tuple[str, str]:
    """A pin belongs to one cache: the encoder's folder under the current cache root, and the preset."""
    return str(cache_dir() / "encoders" / name), preset


def encoder_info(
    name: str, preset: str = "cpu", overrides: dict | None = None, corpus=None
) -> dict:
    """Key, checkpoint path, whether it is trained (and its saved info) -- collects nothing."""
    path = checkpoint_path(name, preset, overrides, corpus)
    out = {"name": name, "preset": preset, "key": cache_key(name, preset, overrides, corpus),
           "path": str(path), "trained": (path / "model.safetensors").is_file(),
           "partial": _partial_path(path).exists(), "stands_in_for": _spec(name).stands_in_for}  # fmt: skip
    if out["trained"]:
        _, _, extra = load_checkpoint(path)
        out.update(
            {
                k: extra.get(k)
                for k in ("steps", "wall_s", "final_train", "final", "train_frames", "eval_frames")
            }
        )
    return out


# ----------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m wamlab.encoders.registry", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    names = [*ENCODERS, "all"]
    p_train = sub.add_parser("train", help="train (or resume) an encoder and cache it")
    p_train.add_argument("name", choices=names)
    p_train.add_argument("--preset", default="cpu")
    p_train.add_argument("--steps", type=int, default=None)
    p_train.add_argument("--no-resume", action="store_true",
                         help="discard the run folder of an interrupted training and start over")
    p_train.add_argument("--force", action="store_true", help="retrain even if cached")
    p_train.add_argument("--device", default=None)
    p_train.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p_train.add_argument("--checkpoint-every", type=int, default=100)
    p_info = sub.add_parser("info", help="show the cache key, path and saved metrics")
    p_info.add_argument("name", choices=names)
    p_info.add_argument("--preset", default="cpu")
    p_collect = sub.add_parser("collect", help="collect (or load) the preset's frame corpus")
    p_collect.add_argument("--preset", default="cpu")
    args = parser.parse_args(argv)

    if args.command == "collect":
        cfg = CORPUS_PRESETS[args.preset][0]
        t0 = time.perf_counter()
        c = collect_frames(cfg, progress=True)
        print(json.dumps({"path": str(_frames.corpus_path(cfg)), "frames": len(c), "flow_frames": c.num_flow,
                          "wall_s": round(time.perf_counter() - t0, 1)}, indent=2))  # fmt: skip
        return 0
    todo = list(ENCODERS) if args.name == "all" else [args.name]
    if args.command == "info":
        for n in todo:
            print(json.dumps(encoder_info(n, args.preset), indent=2, default=str))
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    for n in todo:
        res = train_encoder(n, args.preset, steps=args.steps, resume=not args.no_resume, force=args.force,
                            device=args.device, checkpoint_every=args.checkpoint_every)  # fmt: skip
        summary = {k: res.info.get(k) for k in ("steps", "wall_s", "resumed_from", "final_train", "final",
                                                  "train_frames", "eval_frames")}  # fmt: skip
        print(json.dumps({"name": n, "path": str(res.path), **summary}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
