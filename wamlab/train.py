"""The one training loop of wamlab: every policy trains through :func:`train`, and so do
the objectives of the frozen encoders (:mod:`wamlab.encoders.registry`).

``train(policy, dataset, config, val_dataset=...)`` runs at most ``config.steps``
optimizer steps of AdamW on ``policy.forward(batch) -> (loss, metrics)``, stopping
earlier when the held-out loss has reached a plateau:

* **What it trains**: a :class:`wamlab.policy.Policy`, or any ``nn.Module`` with the same
  training contract: ``forward(batch) -> (loss, metrics)`` (``metrics`` maps names to
  floats), a string ``name`` and a ``config`` whose ``to_dict()`` gives a JSON-able dict
  (both recorded in, and checked against, every checkpoint). Optional methods the loop
  calls when the module has them: ``check_batch(batch, training=True)`` on the first
  batch, ``prepare(dataset, normalizer=...)`` before the first step of a fresh run,
  ``no_weight_decay()`` (parameter names kept out of weight decay, see below) and
  ``after_step(step)`` after every optimizer step (``step`` = the optimizer steps done so
  far, 1 after the first; before the EMA update, the metric row and the checkpoint of
  that step), for updates that are not gradient steps: an EMA teacher, a running
  center, a step counter that schedules live on. State that ``after_step`` changes
  must live in parameters or buffers, so that checkpoints hold it and resume restores it.
* **Optimizer and schedule**: AdamW (weight decay on weights with ``ndim >= 2`` only, not
  on biases / norms / scalars, nor on the parameters named by the module's
  ``no_weight_decay()``); linear warm-up over ``warmup_steps`` from
  ``lr / warmup_steps`` to ``lr``, then ``"cosine"`` (to ``min_lr_ratio * lr`` at the
  last step), ``"linear"`` (same end point) or ``"constant"``; gradient clipping by
  global norm (``grad_clip``); optional EMA of the weights (``ema_decay``); mixed
  precision (bf16 autocast, or fp16 with a GradScaler) on CUDA only (``amp=None`` = on
  when the device is CUDA).
* **Data order** is a deterministic function of ``(seed, step)``: the default
  :class:`EpochSampler` draws one ``torch.randperm`` per epoch from a generator seeded
  by a hash of ``(seed, epoch)`` and cuts it into global batches of
  ``batch_size * world_size`` (dropping the remainder); step ``s`` always gets the same
  global batch, so a run resumed mid-epoch sees exactly the batches of an uninterrupted
  one. Under DDP rank ``r`` takes positions ``r, r + W, ...`` of each global batch (as
  ``DistributedSampler`` does of an epoch), so the union over ranks is the same global
  batch a single process with ``batch_size * W`` sees.
* **Outputs** under ``out_dir`` (rank 0 only): ``metrics.jsonl`` and ``metrics.csv``
  (every ``log_every`` steps, the mean over the window of every name in ``metrics`` plus
  ``lr``, ``grad_norm``, ``samples_per_s``), and ``checkpoints/step_XXXXXXXX/`` every
  ``save_every`` steps and at the end, written atomically (their layout, the best
  checkpoint, resume and :func:`load_policy`: :mod:`wamlab.checkpoint`). With
  ``tensorboard`` the metric rows also go to ``tensorboard/`` as TensorBoard scalars.
* **Validation and early stopping** (``val_dataset`` given and ``eval_every > 0``):
  after every ``eval_every``-th step and after step ``config.steps``, the held-out loss
  is the sample-weighted mean of ``policy.forward(batch)[0]`` over the first
  ``val_batches`` batches of ``batch_size`` samples of ``val_dataset`` in index order
  (collated and normalised like the training batches once, then kept in memory), with
  the policy in eval mode under ``torch.no_grad()``, with the EMA weights when
  ``ema_decay`` is set, and with every RNG (torch, CUDA, Python, NumPy) seeded from
  ``(seed, "validation")``: a flow policy draws the same noise and flow times at every
  evaluation, so the curve compares weights, not draws. The RNG states of the training
  stream are restored afterwards, so a run with validation has, at every step it
  reaches, bit-for-bit the weights of the same run without validation (on CPU). An
  evaluation *improves* when the loss is below ``(1 - min_delta)`` times the loss of
  the last improving evaluation (``min_delta`` relative; the first evaluation always
  improves); after ``patience`` evaluations without improvement the run stops
  (``stop_reason`` ``"plateau"``). The **best** checkpoint is the evaluation with the
  lowest held-out loss: it is written as ``checkpoints/best_XXXXXXXX/`` (weights, EMA,
  config, extra; no training state) when it occurs, older ones are removed at the next
  step checkpoint; :func:`best_checkpoint` finds it and :func:`load_policy` loads it by
  default, while resume continues from the newest ``step_*``. Under DDP every rank
  evaluates the whole held-out set and rank 0's value decides. The learning curve
  (``step``, ``train_loss``: mean training loss since the previous evaluation,
  ``val_loss``) is added to the metric rows of the evaluation steps, returned in
  :class:`TrainResult` and written with the stop step, best step and convergence
  verdict to ``training_summary.json`` (atomically) at the end of every call.
  ``converged`` is True for a plateau stop, False ("not converged") when the run reached
  ``steps`` while still improving (an improvement within the last ``patience``
  evaluations), None without validation, without ``patience``, or when the call stopped
  at ``max_steps_per_run``.
* **Resume** (``resume=True``): if ``out_dir`` holds checkpoints, the newest is loaded and
  training continues from its step, with its plateau state (best loss and step, the
  evaluations since the last improvement, the curve); a run that stopped on a plateau
  is complete (raise ``patience`` to continue it). On CPU with a fixed seed the result
  is bit-for-bit the result of an uninterrupted run (the tests check ``torch.equal``). A
  checkpoint of another policy, or of the same policy with another config, raises
  ValueError naming the differing fields (``device`` may differ); changed training
  settings only warn.
  Randomness inside ``dataset.__getitem__`` running in DataLoader *worker* processes is
  re-seeded deterministically at each (re)start, but is not the stream of an
  uninterrupted run.
* **DDP**: launched by ``torchrun`` (env ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``),
  :func:`train` initialises the process group itself (gloo on CPU, nccl on CUDA,
  device ``cuda:LOCAL_RANK``) unless one exists (``distributed=False``: the call trains
  in its own process alone, as if launched without ``torchrun``), wraps the policy in
  ``DistributedDataParallel``, shards each global batch over ranks, averages the logged
  metrics over ranks, and writes files from rank 0 only. ``batch_size`` is per process.
  Models with batch-dependent layers (BatchNorm) are not equivalent to one process.

Normalisation lives outside the model: a ``normalizer`` is any object with
``state_dict()`` returning JSON-able data (saved in every checkpoint, ``extra.json``
key ``"normalization"``); every batch goes through its ``normalize(batch) -> batch``
(:class:`wamlab.data.Normalizer`), or through ``normalizer(batch)`` if it is a plain
callable, before the forward.

The loop's parts have their own modules: data order (:mod:`wamlab.sampling`), AdamW
groups, schedule and EMA (:mod:`wamlab.optim`), held-out evaluation and early stopping
(:mod:`wamlab.validation`), processes (:mod:`wamlab.distributed`), RNG state
(:mod:`wamlab.rng`), checkpoints (:mod:`wamlab.checkpoint`), the metric files
(:mod:`wamlab.runlog`); ``wamlab train`` is
:func:`wamlab.cli.train_cli`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm.auto import tqdm

from wamlab import keys
from wamlab.bounds import check_device
from wamlab.checkpoint import (
    CHECKPOINTS,
    best_checkpoint,
    best_checkpoint_name,
    latest_checkpoint,
    load_policy,
    prune_best_checkpoints,
    remove_checkpoint_leftovers,
    restore_training_checkpoint,
    save_best_checkpoint,
    save_training_checkpoint,
)
from wamlab.distributed import Dist, barrier, gather, setup_distributed, to_device
from wamlab.errors import CheckpointError, ConfigError, TrainingError
from wamlab.io import plain, save_json
from wamlab.lock import OutputLock
from wamlab.optim import EMA, lr_factor, param_groups
from wamlab.policy import Policy, resolve_device
from wamlab.rng import mix_seed, seed_all
from wamlab.runlog import MetricsLog, TensorBoardLog
from wamlab.sampling import EpochSampler, RankBatches, StepSampler
from wamlab.validation import HeldOut, Plateau

__all__ = [
    "EMA",
    "EpochSampler",
    "StepSampler",
    "TrainConfig",
    "TrainResult",
    "best_checkpoint",
    "latest_checkpoint",
    "load_policy",
    "lr_factor",
    "mix_seed",
    "run_folder_lock",
    "train",
]

log = logging.getLogger(__name__)

SUMMARY = "training_summary.json"


# ----------------------------------------------------------------------------------
# config


@dataclasses.dataclass
class TrainConfig:
    """Settings of :func:`train` (validated on construction, errors name the field).

    Attributes:
        steps: the maximum number of optimizer steps of the run (a resumed run continues
            to it; validation may stop it earlier).
        batch_size: samples per step *per process* (global batch = batch_size * world size).
        lr, weight_decay: AdamW; ``betas`` its moment coefficients.
        warmup_steps: linear warm-up steps.
        schedule: ``"cosine"``, ``"linear"`` or ``"constant"`` after warm-up.
        min_lr_ratio: final lr / lr for cosine and linear.
        grad_clip: max global gradient norm (None = no clipping).
        ema_decay: EMA decay per step (None = no EMA), e.g. 0.999.
        amp: mixed precision: None = on for CUDA devices, True (CUDA only) / False.
        amp_dtype: ``"bfloat16"`` or ``"float16"`` (with a GradScaler).
        seed: seeds the RNGs (rank r uses a hash of (seed, r)) and the data order.
        num_workers: DataLoader worker processes.
        log_every: steps between metric rows (and progress-bar updates).
        save_every: steps between checkpoints (0 = only at the end).
        keep_checkpoints: keep only the newest N checkpoints (0 = keep all).
        out_dir: folder for metrics and checkpoints (None = write nothing).
        device: None = the policy config's device; ``"auto"``, ``"cpu"``, ``"cuda"``...
        progress: show a tqdm progress bar (rank 0).
        max_steps_per_run: stop (with a checkpoint) after this many steps of this call,
            e.g. for time-limited jobs; calling :func:`train` again resumes.
        ddp_find_unused_parameters: passed to DistributedDataParallel (needed by models
            whose forward leaves some parameters unused on some batches).
        distributed: under ``torchrun`` (``WORLD_SIZE > 1`` or a process group that
            exists), train with every process (DDP). False: this process trains alone,
            writes its own files and joins no process group, e.g. for a model that each
            process builds for itself before the distributed run starts.
        eval_every: steps between held-out evaluations (0 = no validation); the last
            step (``steps``) is always evaluated. Needs ``train(..., val_dataset=...)``.
        val_batches: the held-out loss uses at most this many batches of ``batch_size``.
        patience: evaluations without improvement after which training stops (None =
            never stop early; the run goes to ``steps``).
        min_delta: the relative decrease of the held-out loss that counts as an
            improvement (0.01: 1% below the loss of the last improving evaluation).
        val_fraction: the share of episodes that :func:`train_cli` holds out for
            validation (:func:`train` itself takes a ``val_dataset``).
        tensorboard: also write every metric row to ``<out_dir>/tensorboard/`` through
            ``torch.utils.tensorboard.SummaryWriter`` (rank 0; needs ``out_dir`` and the
            ``tensorboard`` package): ``train/loss``, ``train/lr``, the other training
            metrics as ``train/<name>``, and at evaluations ``held_out/loss`` and
            ``held_out/train_loss``. A resumed run drops the events after its checkpoint.
    """

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: str = "cosine"
    min_lr_ratio: float = 0.0
    grad_clip: float | None = 1.0
    ema_decay: float | None = None
    amp: bool | None = None
    amp_dtype: str = "bfloat16"
    seed: int = 0
    num_workers: int = 0
    log_every: int = 10
    save_every: int = 0
    keep_checkpoints: int = 0
    out_dir: str | None = None
    device: str | None = None
    progress: bool = True
    max_steps_per_run: int | None = None
    ddp_find_unused_parameters: bool = False
    distributed: bool = True
    eval_every: int = 100
    val_batches: int = 8
    patience: int | None = 10
    min_delta: float = 0.01
    val_fraction: float = 0.1
    tensorboard: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.betas, list):
            self.betas = tuple(self.betas)
        if isinstance(self.out_dir, os.PathLike):
            self.out_dir = os.fspath(self.out_dir)

        def bad(field: str, why: str) -> ConfigError:
            return ConfigError(f"TrainConfig.{field} {why}, got {getattr(self, field)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        for f, lo in (("steps", 1), ("batch_size", 1), ("warmup_steps", 0), ("seed", 0),
                      ("num_workers", 0), ("log_every", 1), ("save_every", 0), ("keep_checkpoints", 0),
                      ("eval_every", 0), ("val_batches", 1)):
            v = getattr(self, f)
            if not is_int(v) or v < lo:
                raise bad(f, f"must be an int >= {lo}")
        if not is_num(self.lr) or self.lr <= 0:
            raise bad("lr", "must be a positive number")
        if not is_num(self.weight_decay) or self.weight_decay < 0:
            raise bad("weight_decay", "must be a number >= 0")
        if (not isinstance(self.betas, tuple) or len(self.betas) != 2
                or not all(is_num(b) and 0 <= b < 1 for b in self.betas)):
            raise bad("betas", "must be two numbers in [0, 1)")
        if self.schedule not in ("cosine", "linear", "constant"):
            raise bad("schedule", "must be 'cosine', 'linear' or 'constant'")
        if not is_num(self.min_lr_ratio) or not 0 <= self.min_lr_ratio <= 1:
            raise bad("min_lr_ratio", "must be in [0, 1]")
        if self.grad_clip is not None and (not is_num(self.grad_clip) or self.grad_clip <= 0):
            raise bad("grad_clip", "must be a positive number or None")
        if self.ema_decay is not None and (not is_num(self.ema_decay) or not 0 <= self.ema_decay < 1):
            raise bad("ema_decay", "must be in [0, 1) or None")
        if self.amp not in (None, True, False):
            raise bad("amp", "must be None (auto), True or False")
        if self.amp_dtype not in ("bfloat16", "float16"):
            raise bad("amp_dtype", "must be 'bfloat16' or 'float16'")
        if self.max_steps_per_run is not None and (not is_int(self.max_steps_per_run) or self.max_steps_per_run < 1):
            raise bad("max_steps_per_run", "must be an int >= 1 or None")
        if self.patience is not None and (not is_int(self.patience) or self.patience < 1):
            raise bad("patience", "must be an int >= 1 or None")
        if not is_num(self.min_delta) or not 0 <= self.min_delta < 1:
            raise bad("min_delta", "must be a number in [0, 1) (relative)")
        if not is_num(self.val_fraction) or not 0 <= self.val_fraction < 1:
            raise bad("val_fraction", "must be a number in [0, 1)")
        if self.out_dir is not None and not isinstance(self.out_dir, str):
            raise bad("out_dir", "must be a path or None")
        if not isinstance(self.tensorboard, bool):
            raise bad("tensorboard", "must be true or false")
        if not isinstance(self.distributed, bool):
            raise bad("distributed", "must be true or false")
        if self.tensorboard and self.out_dir is None:
            raise bad("tensorboard", "needs an out_dir to write to (out_dir is None)")
        if self.device is not None:
            check_device(self.device, "TrainConfig.device")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"TrainConfig has no field(s) {unknown}")
        return cls(**dict(data))


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
        step: optimizer steps completed (== config.steps unless stopped early).
        start_step: step the call started from (> 0 when resumed).
        metrics: the last logged row (window means), ``{}`` if nothing was logged.
        history: every row logged by this call.
        checkpoint: the last checkpoint written (None without out_dir).
        out_dir: the run folder (None without out_dir).
        wall_s: seconds of the whole call; ``loop_s`` seconds of the step loop only.
        samples_per_s: global samples per second over the step loop (held-out
            evaluations and checkpoint writes excluded).
        world_size: processes that trained.
        max_steps: ``config.steps``.
        stop_reason: ``"plateau"`` (patience ran out), ``"max_steps"`` (reached
            ``config.steps``) or ``"max_steps_per_run"`` (this call's budget; resumable).
        converged: True after a plateau stop, False when ``steps`` was reached while the
            held-out loss was still improving (an improvement within the last
            ``patience`` evaluations: "not converged"); None without validation, with
            ``patience`` None, or when stopped by ``max_steps_per_run``.
        best_step, best_val_loss: the evaluation with the lowest held-out loss (None
            without one); ``best_checkpoint`` its folder (None without out_dir).
        curve: every evaluation of the run (resumed calls included), oldest first:
            ``{"step", "train_loss", "val_loss"}``.
        val_s: seconds this call spent on held-out evaluations (inside ``loop_s``).
        save_s: seconds this call spent writing checkpoints (inside ``loop_s``).
        loop_cpu_s: CPU seconds of this process in the step loop, evaluations and
            checkpoint writes excluded (all threads; a load-independent measure on CPU).
    """

    step: int
    start_step: int
    metrics: dict[str, float]
    history: list[dict[str, float]]
    checkpoint: Path | None
    out_dir: Path | None
    wall_s: float
    loop_s: float
    samples_per_s: float
    world_size: int
    max_steps: int = 0
    stop_reason: str = "max_steps"
    converged: bool | None = None
    best_step: int | None = None
    best_val_loss: float | None = None
    best_checkpoint: Path | None = None
    curve: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    val_s: float = 0.0
    save_s: float = 0.0
    loop_cpu_s: float = 0.0

    def summary(self) -> str:
        """One line: the step reached, why training stopped, the best held-out loss and
        the convergence verdict, e.g. ``"step 340/1000, stopped on a plateau; best
        val_loss 0.0213 at step 240; converged"``."""
        why = {"plateau": "stopped on a plateau", "max_steps": "reached max_steps",
               "max_steps_per_run": "paused at max_steps_per_run (resume to continue)"}[self.stop_reason]
        parts = [f"step {self.step}/{self.max_steps}, {why}"]
        if self.best_step is not None:
            parts.append(f"best val_loss {self.best_val_loss:.4g} at step {self.best_step}")
        else:
            parts.append("no validation")
        if self.converged is True:
            parts.append("converged")
        elif self.converged is False:
            parts.append("not converged")
        return "; ".join(parts)

    #: the fields a cached build records about its training (:meth:`record`)
    RECORD_FIELDS = ("step", "start_step", "max_steps", "stop_reason", "converged", "best_step", "best_val_loss",
                     "wall_s", "loop_s", "val_s", "samples_per_s", "curve", "metrics")

    def record(self) -> dict[str, Any]:
        """:data:`RECORD_FIELDS` as JSON-ready data: what a cached run's manifest keeps."""
        return {name: plain(getattr(self, name)) for name in self.RECORD_FIELDS}

    def summary_dict(self) -> dict[str, Any]:
        """What ``training_summary.json`` holds."""
        return {"stop_step": self.step, "best_step": self.best_step, "best_val_loss": self.best_val_loss,
                "max_steps": self.max_steps, "stop_reason": self.stop_reason, "converged": self.converged,
                "curve": [dict(e) for e in self.curve]}


# ----------------------------------------------------------------------------------
# the loop


def _collate(samples: list[Mapping[str, Any]]) -> dict[str, Any]:
    try:
        return torch.utils.data.default_collate(samples)
    except (RuntimeError, TypeError, KeyError) as exc:
        if samples and isinstance(samples[0], Mapping):
            for key in samples[0]:
                try:
                    torch.utils.data.default_collate([s[key] for s in samples])
                except KeyError:
                    raise KeyError(f"a sample lacks key {key!r} that other samples have") from None
                except (RuntimeError, TypeError) as inner:
                    raise ValueError(f"cannot batch dataset key {key!r}: {inner}") from None
        raise ValueError(f"cannot batch dataset samples: {exc}") from exc


def train(
    policy: Policy | nn.Module,
    dataset: torch.utils.data.Dataset,
    config: TrainConfig | None = None,
    normalizer: Any = None,
    sampler: StepSampler | None = None,
    resume: bool = True,
    *,
    collate_fn: Any = None,
    val_dataset: torch.utils.data.Dataset | None = None,
    data_record: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``policy`` on ``dataset`` (see the module docstring).

    Args:
        policy: any :class:`wamlab.policy.Policy`, or a module with the training contract
            of the module docstring; moved to the training device.
        dataset: map-style dataset of dicts of tensors with LeRobot keys (``task``
            strings are batched into lists).
        config: :class:`TrainConfig` (default: ``TrainConfig()``).
        normalizer: optional; ``state_dict()`` saved with checkpoints; every batch goes
            through ``normalizer.normalize(batch)`` (e.g. :class:`wamlab.data.Normalizer`),
            or ``normalizer(batch)`` if it has no ``normalize`` but is callable.
        sampler: a :class:`StepSampler` (default :class:`EpochSampler` over the dataset).
        resume: continue from the newest checkpoint in ``config.out_dir`` if any.
        collate_fn: batches a list of samples (default: ``default_collate`` with errors
            naming the key; pass ``wamlab.data.collate`` for mixtures of sources).
        val_dataset: held-out samples in the format of ``dataset`` (same collate_fn and
            normalizer); with ``config.eval_every > 0`` the held-out loss decides the
            best checkpoint and the plateau stop. None: no validation.
        data_record: JSON-able facts about the training data (``train_cli`` records the
            dataset folder and its image sizes), kept in every checkpoint's ``extra.json``
            under ``"data"``; ``wamlab eval`` checks its ``--image-size`` against it.

    While it runs, ``config.out_dir`` is locked (:class:`wamlab.lock.OutputLock`): a second
    run into the same folder is refused. Temp folders left there by a killed checkpoint
    write are removed first.
    """
    t_call = time.perf_counter()
    config = config or TrainConfig()
    _check_trainable(policy)
    if normalizer is not None and not callable(getattr(normalizer, "state_dict", None)):
        raise TypeError("normalizer must have a state_dict() method")
    device = resolve_device(config.device if config.device is not None
                            else getattr(policy.config, "device", None))
    d, device = setup_distributed(device) if config.distributed else (Dist(), device)
    try:
        with run_folder_lock(config.out_dir, main=d.main):
            if config.out_dir and d.main:
                remove_checkpoint_leftovers(config.out_dir)
            return _train(policy, dataset, config, normalizer, sampler, resume, device, d, t_call,
                          collate_fn or _collate, val_dataset, data_record)
    finally:
        if d.created:
            dist.destroy_process_group()


def _check_trainable(policy: Any) -> None:
    """TypeError naming what ``policy`` lacks of the training contract (module docstring)."""
    if isinstance(policy, Policy):
        return
    if not isinstance(policy, nn.Module):
        raise TypeError(f"train() needs a wamlab Policy or an nn.Module with its training contract, "
                        f"got {type(policy).__name__}")
    missing = []
    if not isinstance(getattr(policy, "name", None), str) or not policy.name:
        missing.append("a string `name`")
    if not callable(getattr(getattr(policy, "config", None), "to_dict", None)):
        missing.append("a `config` with to_dict()")
    if missing:
        raise TypeError(f"train() cannot train {type(policy).__name__}: it is not a wamlab Policy and lacks "
                        f"{' and '.join(missing)} (its checkpoints record both)")


def _batch_source(dataset: Any, batch: Any) -> str:
    """Where a batch came from, for messages: the dataset folder (found through the
    ``dataset`` / ``root`` attributes of the wrappers) and the batch's episodes."""
    root, obj = None, dataset
    for _ in range(6):
        if obj is None:
            break
        if getattr(obj, "root", None) is not None:
            root = obj.root
            break
        obj = getattr(obj, "dataset", None) or getattr(obj, "base", None)
    text = f"dataset {root}" if root is not None else f"dataset {type(dataset).__name__}"
    ep = batch.get(keys.EPISODE_INDEX) if isinstance(batch, Mapping) else None
    if isinstance(ep, torch.Tensor) and ep.numel():
        eps = sorted({int(e) for e in ep.reshape(-1).tolist()})
        text += f", episodes {eps[:8]}{' ...' if len(eps) > 8 else ''} in this batch"
    return text


def run_folder_lock(out_dir: str | os.PathLike | None, *, main: bool = True):
    """The run folder's :class:`~wamlab.lock.OutputLock` (nothing without a folder, or off
    the main rank: only rank 0 writes)."""
    if not out_dir or not main:
        return contextlib.nullcontext()
    return OutputLock(out_dir, what="wamlab train")


def _train(policy, dataset, config, normalizer, sampler, resume, device, d: Dist, t_call,
           collate_fn, val_dataset, data_record=None) -> TrainResult:
    norm_fn = None
    if normalizer is not None:
        norm_fn = getattr(normalizer, "normalize", None)
        if not callable(norm_fn):
            norm_fn = normalizer if callable(normalizer) else None
    use_amp = device.type == "cuda" if config.amp is None else config.amp
    if use_amp and device.type != "cuda":
        raise ConfigError(f"TrainConfig.amp=True needs a CUDA device, training is on {device}")
    amp_dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
    global_batch = config.batch_size * d.world
    n = len(dataset)
    if n < global_batch:
        raise ConfigError(f"dataset has {n} samples, fewer than one global batch of {global_batch} "
                         f"(batch_size {config.batch_size} x {d.world} processes)")
    sampler = sampler if sampler is not None else EpochSampler(n, seed=config.seed)
    if not isinstance(sampler, StepSampler):
        raise TypeError("sampler must implement batch_indices(step, batch_size), state_dict(), load_state_dict()")
    val_on = val_dataset is not None and config.eval_every > 0
    if val_dataset is not None and not val_on:
        log.info("val_dataset given but TrainConfig.eval_every is 0: no validation")
    held_out = (HeldOut(val_dataset, config.batch_size, config.val_batches, collate_fn, norm_fn, config.seed,
                         device) if val_on else None)

    out = Path(config.out_dir) if config.out_dir else None
    if callable(getattr(policy, "prepare", None)) and (out is None or latest_checkpoint(out) is None):
        # data-dependent set-up before the first step (e.g. BeT's k-means action bins);
        # a resumed run restores it from the checkpoint's buffers instead
        policy.prepare(dataset, normalizer=normalizer)
    policy.to(device)
    optimizer = torch.optim.AdamW(param_groups(policy, config.weight_decay), lr=config.lr,
                                  betas=config.betas, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    scaler = torch.amp.GradScaler("cuda") if use_amp and amp_dtype == torch.float16 else None
    ema = EMA(policy, config.ema_decay) if config.ema_decay is not None else None

    start = 0
    ckpt = latest_checkpoint(out) if out is not None else None
    if ckpt is not None and not resume:
        raise CheckpointError(
            f"{out} already holds checkpoints ({ckpt.name}); pass resume=True to continue that run, "
            "or choose another out_dir"
        )
    plateau, t_sum, t_count = Plateau(), 0.0, 0  # t_*: this rank's training loss since the last evaluation
    if ckpt is not None:
        start, saved_plateau, (t_sum, t_count) = restore_training_checkpoint(ckpt, policy, optimizer, scheduler, scaler, ema,
                                                          sampler, config, device, d)
        plateau = saved_plateau or plateau
        if out is not None and d.main:
            prune_best_checkpoints(out, after=start)  # best checkpoints of steps after the resumed one are replayed
    else:
        seed_all(mix_seed(config.seed, d.rank))
    stop = config.steps if config.max_steps_per_run is None else min(config.steps, start + config.max_steps_per_run)
    if val_on and plateau.exhausted(config.patience):
        stop = start  # the run already ended on a plateau

    model: nn.Module = policy
    if d.world > 1:
        model = DDP(policy, device_ids=[device.index] if device.type == "cuda" else None,
                    find_unused_parameters=config.ddp_find_unused_parameters)

    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=RankBatches(sampler, start, stop, config.batch_size, d.rank, d.world),
        num_workers=config.num_workers,
        collate_fn=collate_fn,
        pin_memory=device.type == "cuda",
        # the loader draws its worker base seed from this generator, not the global RNG
        generator=torch.Generator().manual_seed(mix_seed(config.seed, d.rank, start)),
    )
    logger = MetricsLog(out, start if ckpt is not None else None) if (out is not None and d.main) else None
    board = (TensorBoardLog(out, start if ckpt is not None else None)
             if (config.tensorboard and out is not None and d.main) else None)
    bar = tqdm(total=config.steps, initial=start, desc=f"train {policy.name}", dynamic_ncols=True,
               disable=not (config.progress and d.main))
    check_batch = getattr(policy, "check_batch", None)
    after_step = getattr(policy, "after_step", None)
    history: list[dict[str, float]] = []
    sums: dict[str, float] = {}
    window, grad_norm_sum = 0, None
    last_ckpt: Path | None = ckpt
    last_row: dict[str, float] = {}
    step = start
    policy.train()
    t_val = t_save = 0.0
    cpu_aside = 0.0  # process CPU seconds of evaluations and checkpoint writes
    t_loop = t_window = time.perf_counter()
    cpu_loop = time.process_time()
    try:
        for batch in loader:
            if step == start and callable(check_batch):
                check_batch(batch, training=True)
            if norm_fn is not None:
                batch = norm_fn(batch)
            batch = to_device(batch, device)
            with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                loss, metrics = model(batch)
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss).backward()
                scaler.unscale_(optimizer)
            else:
                loss.backward()
            if config.grad_clip is not None:
                gn = torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip).detach()
                grad_norm_sum = gn if grad_norm_sum is None else grad_norm_sum + gn
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            lr_now = scheduler.get_last_lr()[0]
            scheduler.step()
            step += 1
            if callable(after_step):
                after_step(step)
            if ema is not None:
                ema.update()
            window += 1
            for k, v in metrics.items():
                v = float(v)
                if not math.isfinite(v):
                    raise TrainingError(f"non-finite metric {k!r} = {v} at step {step} "
                                        f"({_batch_source(dataset, batch)}; metrics: {metrics}); check the "
                                        "data with WamDataset(root).check(), or lower lr")
                sums[k] = sums.get(k, 0.0) + v
            if val_on:
                t_sum += float(metrics["loss"]) if "loss" in metrics else float(loss.detach())
                t_count += 1
            bar.update(1)

            val_row: dict[str, float] = {}
            stopping = False
            if val_on and (step % config.eval_every == 0 or step == config.steps):
                t0, t_save_before, c0 = time.perf_counter(), t_save, time.process_time()
                value = held_out.loss(policy, ema, use_amp, amp_dtype)
                ranks = gather((value, t_sum, t_count), d)
                value = ranks[0][0]  # rank 0 decides, so every rank stops at the same step
                if not math.isfinite(value):
                    raise TrainingError(f"non-finite held-out loss {value} at step {step} "
                                        f"(held-out data: {_batch_source(val_dataset, None)})")
                n_train = sum(r[2] for r in ranks)
                train_loss = sum(r[1] for r in ranks) / n_train if n_train else None
                t_sum, t_count = 0.0, 0
                if plateau.update(step, value, train_loss, config.min_delta) and out is not None:
                    t1 = time.perf_counter()
                    save_best_checkpoint(out, step, value, policy, ema, normalizer, config, d, data_record)
                    t_save += time.perf_counter() - t1
                stopping = plateau.exhausted(config.patience)
                val_row = {"val_loss": value} if train_loss is None else {"val_loss": value, "train_loss": train_loss}
                spent = time.perf_counter() - t0
                t_val += spent - (t_save - t_save_before)
                t_window += spent  # the metric rows' samples_per_s leave evaluations out
                cpu_aside += time.process_time() - c0

            if step % config.log_every == 0 or step == stop or val_row:
                now = time.perf_counter()
                local = {k: v / window for k, v in sums.items()}
                if grad_norm_sum is not None:
                    local["grad_norm"] = float(grad_norm_sum) / window
                rows = gather(local, d)
                row: dict[str, float] = {"step": step, "epoch": step * global_batch / n, "lr": lr_now}
                for k in local:
                    row[k] = sum(r.get(k, 0.0) for r in rows) / len(rows)
                row["samples_per_s"] = window * global_batch / max(now - t_window, 1e-9)
                row.update(val_row)
                history.append(row)
                last_row = row
                if logger is not None:
                    logger.write(row)
                if board is not None:
                    board.write(row)
                post = {"loss": f"{row.get('loss', float('nan')):.4g}", "lr": f"{lr_now:.2e}"}
                if plateau.best_val is not None:
                    post["best_val"] = f"{plateau.best_val:.4g}@{plateau.best_step}"
                bar.set_postfix(post)
                sums, window, grad_norm_sum, t_window = {}, 0, None, time.perf_counter()

            if out is not None and (
                (config.save_every and step % config.save_every == 0) or step == stop or stopping
            ):
                t1, c1 = time.perf_counter(), time.process_time()
                last_ckpt = save_training_checkpoint(out, step, policy, optimizer, scheduler, scaler, ema, sampler,
                                  normalizer, config, last_row, d, device, plateau, (t_sum, t_count),
                                  data_record)
                t_save += time.perf_counter() - t1
                t_window += time.perf_counter() - t1
                cpu_aside += time.process_time() - c1
            if stopping:
                break
    finally:
        bar.close()
        if board is not None:
            board.close()
    loop_s = time.perf_counter() - t_loop
    loop_cpu_s = time.process_time() - cpu_loop - cpu_aside
    barrier(d)
    done = step - start
    if val_on and plateau.exhausted(config.patience):
        stop_reason = "plateau"
    else:
        stop_reason = "max_steps" if step >= config.steps else "max_steps_per_run"
    converged: bool | None = None
    if val_on and plateau.curve and config.patience is not None and stop_reason != "max_steps_per_run":
        converged = stop_reason == "plateau" or plateau.since >= config.patience
    best_path = (out / CHECKPOINTS / best_checkpoint_name(plateau.best_step)
                 if out is not None and plateau.best_step is not None else None)
    result = TrainResult(
        step=step, start_step=start, metrics=last_row, history=history, checkpoint=last_ckpt,
        out_dir=out, wall_s=time.perf_counter() - t_call, loop_s=loop_s,
        samples_per_s=done * global_batch / (loop_s - t_val - t_save) if done and loop_s > t_val + t_save else 0.0,
        world_size=d.world, max_steps=config.steps, stop_reason=stop_reason, converged=converged,
        best_step=plateau.best_step, best_val_loss=plateau.best_val, best_checkpoint=best_path,
        curve=[dict(e) for e in plateau.curve], val_s=t_val, save_s=t_save, loop_cpu_s=loop_cpu_s,
    )
    if out is not None and d.main:
        save_json(out / SUMMARY, result.summary_dict())
    return result
