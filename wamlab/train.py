"""The one training loop of wamlab: every policy trains through :func:`train`.

``train(policy, dataset, config, val_dataset=...)`` runs at most ``config.steps``
optimizer steps of AdamW on ``policy.forward(batch) -> (loss, metrics)``, stopping
earlier when the held-out loss has reached a plateau:

* **Optimizer and schedule**: AdamW (weight decay on weights with ``ndim >= 2`` only, not
  on biases / norms / scalars); linear warm-up over ``warmup_steps`` from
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
  ``save_every`` steps and at the end, each written atomically by
  :func:`wamlab.io.save_checkpoint`::

      model.safetensors     the policy's weights
      config.json           {"policy": {"name", "config"}, "train": TrainConfig}
      extra.json            step, world size, last metrics, "normalization": the
                            normalizer's state_dict() (None without a normalizer),
                            "best_step" / "best_val_loss" (None without validation)
      ema.safetensors       EMA weights (when ema_decay is set)
      training_state.pt     optimizer, scheduler, grad scaler, sampler state, the
                            RNG states (torch, CUDA, Python, NumPy) of every rank and
                            the plateau state (below)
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
  device ``cuda:LOCAL_RANK``) unless one exists, wraps the policy in
  ``DistributedDataParallel``, shards each global batch over ranks, averages the logged
  metrics over ranks, and writes files from rank 0 only. ``batch_size`` is per process.
  Models with batch-dependent layers (BatchNorm) are not equivalent to one process.

Normalisation lives outside the model: a ``normalizer`` is any object with
``state_dict()`` returning JSON-able data (saved in every checkpoint, ``extra.json``
key ``"normalization"``); every batch goes through its ``normalize(batch) -> batch``
(:class:`wamlab.data.Normalizer`), or through ``normalizer(batch)`` if it is a plain
callable, before the forward.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import random
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor, nn

from wamlab.errors import (
    CheckpointError,
    CheckpointNotFoundError,
    ConfigError,
    ConfigFileError,
    CorruptFileError,
    DatasetError,
    TrainingError,
)
from wamlab.io import atomic_write, load_checkpoint, save_checkpoint
from wamlab.policy import Policy, make_policy, policy_class, resolve_device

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
    "train",
]

log = logging.getLogger(__name__)

CHECKPOINTS = "checkpoints"
TRAINING_STATE = "training_state.pt"
EMA_FILE = "ema.safetensors"
METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
SUMMARY = "training_summary.json"
BEST_PREFIX = "best_"

# TrainConfig fields whose change on resume is expected (no warning)
_BENIGN_TRAIN_FIELDS = {"steps", "log_every", "save_every", "out_dir", "device", "num_workers",
                        "progress", "max_steps_per_run", "keep_checkpoints", "ddp_find_unused_parameters",
                        "patience"}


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
        eval_every: steps between held-out evaluations (0 = no validation); the last
            step (``steps``) is always evaluated. Needs ``train(..., val_dataset=...)``.
        val_batches: the held-out loss uses at most this many batches of ``batch_size``.
        patience: evaluations without improvement after which training stops (None =
            never stop early; the run goes to ``steps``).
        min_delta: the relative decrease of the held-out loss that counts as an
            improvement (0.01: 1% below the loss of the last improving evaluation).
        val_fraction: the share of episodes that :func:`train_cli` holds out for
            validation (:func:`train` itself takes a ``val_dataset``).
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
    eval_every: int = 100
    val_batches: int = 8
    patience: int | None = 10
    min_delta: float = 0.01
    val_fraction: float = 0.1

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
        if self.device is not None:
            from wamlab.bounds import check_device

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

    def summary_dict(self) -> dict[str, Any]:
        """What ``training_summary.json`` holds."""
        return {"stop_step": self.step, "best_step": self.best_step, "best_val_loss": self.best_val_loss,
                "max_steps": self.max_steps, "stop_reason": self.stop_reason, "converged": self.converged,
                "curve": [dict(e) for e in self.curve]}


# ----------------------------------------------------------------------------------
# seeds, schedule, data order


def mix_seed(*values: int) -> int:
    """A 63-bit seed from integers (BLAKE2b; stable across processes and platforms)."""
    data = ",".join(str(int(v)) for v in values).encode()
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little") >> 1


def lr_factor(step: int, config: TrainConfig) -> float:
    """Multiplier of ``config.lr`` for the update at ``step`` (0-based)."""
    w = config.warmup_steps
    if step < w:
        return (step + 1) / w
    if config.schedule == "constant":
        return 1.0
    span = max(1, config.steps - w)
    progress = min(1.0, (step - w) / span)
    lo = config.min_lr_ratio
    if config.schedule == "linear":
        return lo + (1.0 - lo) * (1.0 - progress)
    return lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * progress))


@runtime_checkable
class StepSampler(Protocol):
    """Data order as a function of the step: ``batch_indices(step, global_batch_size)``.

    ``state_dict()`` / ``load_state_dict()`` are saved in / restored from checkpoints.
    """

    def batch_indices(self, step: int, batch_size: int) -> Sequence[int]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


class EpochSampler:
    """Shuffled epochs: epoch ``e`` is ``randperm(n)`` from a generator seeded by
    ``mix_seed(seed, e)``; step ``s`` takes global batch ``s mod (n // B)`` of epoch
    ``s // (n // B)`` (the last ``n mod B`` indices of each epoch are dropped)."""

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True) -> None:
        if n < 1:
            raise ConfigError(f"EpochSampler: dataset is empty (n={n})")
        self.n, self.seed, self.shuffle = int(n), int(seed), bool(shuffle)
        self._epoch: int | None = None
        self._perm: Tensor | None = None

    def _permutation(self, epoch: int) -> Tensor:
        if epoch != self._epoch:
            if self.shuffle:
                g = torch.Generator().manual_seed(mix_seed(self.seed, epoch))
                self._perm = torch.randperm(self.n, generator=g)
            else:
                self._perm = torch.arange(self.n)
            self._epoch = epoch
        return self._perm

    def batches_per_epoch(self, batch_size: int) -> int:
        return self.n // batch_size

    def batch_indices(self, step: int, batch_size: int) -> list[int]:
        per_epoch = self.batches_per_epoch(batch_size)
        if per_epoch < 1:
            raise ConfigError(
                f"dataset has {self.n} samples, fewer than one global batch of {batch_size}"
            )
        epoch, i = divmod(step, per_epoch)
        return self._permutation(epoch)[i * batch_size : (i + 1) * batch_size].tolist()

    def state_dict(self) -> dict[str, Any]:
        return {"kind": "EpochSampler", "n": self.n, "seed": self.seed, "shuffle": self.shuffle}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != "EpochSampler":
            log.warning("checkpoint sampler state is %r, not EpochSampler; data order may differ", state.get("kind"))
            return
        if state.get("n") != self.n:
            log.warning("dataset size changed since the checkpoint (%s -> %s): the data order differs "
                        "from the original run", state.get("n"), self.n)
        if (state.get("seed"), state.get("shuffle")) != (self.seed, self.shuffle):
            log.warning("sampler seed/shuffle changed since the checkpoint: the data order differs")


class _RankBatches(torch.utils.data.Sampler):
    """Batch sampler for DataLoader: this rank's share of the global batch of each step."""

    def __init__(self, sampler: StepSampler, start: int, stop: int, batch_size: int, rank: int, world: int) -> None:
        self.sampler, self.start, self.stop = sampler, start, stop
        self.batch_size, self.rank, self.world = batch_size, rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        global_batch = self.batch_size * self.world
        for step in range(self.start, self.stop):
            idx = list(self.sampler.batch_indices(step, global_batch))
            if len(idx) != global_batch:
                raise ValueError(f"sampler gave {len(idx)} indices for step {step}, expected {global_batch}")
            yield idx[self.rank :: self.world]


# ----------------------------------------------------------------------------------
# EMA


class EMA:
    """Exponential moving average of a module's weights.

    ``shadow <- decay * shadow + (1 - decay) * param`` after every optimizer step (float32
    for floating tensors); buffers (and non-float tensors) are copied. Keys are the
    module's ``state_dict`` keys (shared submodules appear under each of their names).
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = float(decay)
        self.module = module
        self.shadow = {k: v.detach().clone().float() if v.is_floating_point() else v.detach().clone()
                       for k, v in module.state_dict().items()}

    @torch.no_grad()
    def update(self) -> None:
        shadows, values = [], []
        for k, v in self.module.state_dict(keep_vars=True).items():
            if isinstance(v, nn.Parameter) and v.is_floating_point():
                shadows.append(self.shadow[k])
                values.append(v.detach().float())
            else:
                self.shadow[k].copy_(v.detach())
        if shadows:
            torch._foreach_lerp_(shadows, values, 1.0 - self.decay)

    def state_dict(self) -> dict[str, Tensor]:
        return dict(self.shadow)

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        missing = sorted(set(self.shadow) - set(state))
        if missing:
            raise CheckpointError(f"EMA state lacks keys {missing[:5]}")
        for k in self.shadow:
            self.shadow[k].copy_(state[k])

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        """Load the EMA weights into ``module`` (same architecture)."""
        sd = module.state_dict()
        module.load_state_dict({k: self.shadow[k].to(sd[k].dtype) for k in sd})


# ----------------------------------------------------------------------------------
# distributed


@dataclasses.dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    created: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device: torch.device) -> tuple[_Dist, torch.device]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        info = _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), False)
    else:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return _Dist(), device
        if not dist.is_available():
            raise RuntimeError("WORLD_SIZE > 1 but torch.distributed is not available")
        rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", 0))
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(local)
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
        info = _Dist(rank, world, local, True)
    if device.type == "cuda" and info.world > 1:
        device = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(device)
    return info, device


def _gather(obj: Any, d: _Dist) -> list[Any]:
    if d.world == 1:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out


def _barrier(d: _Dist) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


# ----------------------------------------------------------------------------------
# RNG state


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - the global NumPy RNG that user code may draw from
    torch.manual_seed(seed)


def _rng_state(device: torch.device) -> dict[str, Any]:
    name, keys_, pos, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 - saved for resume
    state = {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": {"name": name, "keys": torch.from_numpy(keys_.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(gauss)},
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],  # noqa: NPY002
                         n["has_gauss"], n["cached_gaussian"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


@contextlib.contextmanager
def _fixed_rng(seed: int, device: torch.device) -> Iterator[None]:
    """Run the block with every RNG (torch CPU, ``device``'s CUDA generator, Python,
    NumPy) seeded from ``seed``; restore their previous states afterwards."""
    saved = _rng_state(device)
    try:
        random.seed(seed)
        np.random.seed(seed % 2**32)  # noqa: NPY002 - the global NumPy RNG that user code may draw from
        torch.default_generator.manual_seed(seed)
        if device.type == "cuda":
            with torch.cuda.device(device):
                torch.cuda.manual_seed(seed)
        yield
    finally:
        _set_rng_state(saved, device)


# ----------------------------------------------------------------------------------
# checkpoints


def _ckpt_name(step: int) -> str:
    return f"step_{step:08d}"


def latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """Newest complete checkpoint ``<out_dir>/checkpoints/step_*`` (or None)."""
    root = Path(out_dir) / CHECKPOINTS
    if not root.is_dir():
        return None
    found = []
    for p in root.iterdir():
        if p.is_dir() and p.name.startswith("step_") and p.name[5:].isdigit() and (p / "model.safetensors").is_file():
            found.append((int(p.name[5:]), p))
    return max(found)[1] if found else None


def _best_name(step: int) -> str:
    return f"{BEST_PREFIX}{step:08d}"


def _best_dirs(out_dir: Path) -> list[tuple[int, Path]]:
    root = out_dir / CHECKPOINTS
    if not root.is_dir():
        return []
    n = len(BEST_PREFIX)
    return sorted((int(p.name[n:]), p) for p in root.iterdir()
                  if p.is_dir() and p.name.startswith(BEST_PREFIX) and p.name[n:].isdigit())


def best_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The run's best checkpoint ``<out_dir>/checkpoints/best_XXXXXXXX`` (lowest held-out
    loss), or None when the run has none.

    With step checkpoints present it is the best step recorded by the newest of them
    (``extra.json`` ``"best_step"``), so that it always matches the state a resume
    continues from; without any, the newest complete ``best_*`` folder.
    """
    out_dir = Path(out_dir)
    latest = latest_checkpoint(out_dir)
    if latest is not None:
        from wamlab.io import load_json

        extra = load_json(latest / "extra.json") if (latest / "extra.json").is_file() else {}
        step = extra.get("best_step") if isinstance(extra, Mapping) else None
        if not isinstance(step, int):
            return None
        path = out_dir / CHECKPOINTS / _best_name(step)
        return path if (path / "model.safetensors").is_file() else None
    found = [p for _, p in _best_dirs(out_dir) if (p / "model.safetensors").is_file()]
    return found[-1] if found else None


def _prune_best(out_dir: Path, keep: int | None = None, after: int | None = None) -> None:
    """Remove the ``best_*`` folders other than ``best_<keep>`` (``after`` given: only
    those of steps after ``after``)."""
    import shutil

    for step, path in _best_dirs(out_dir):
        if (after is not None and step > after) or (after is None and step != keep):
            shutil.rmtree(path, ignore_errors=True)


def _policy_record(policy: Policy) -> dict[str, Any]:
    return {"name": policy.name, "config": policy.config.to_dict()}


def _check_policy_matches(ckpt: Path, saved: Mapping[str, Any], policy: Policy) -> None:
    name = saved.get("name")
    if name != policy.name:
        raise CheckpointError(
            f"cannot resume from {ckpt}: it was written by policy {name!r}, not {policy.name!r} "
            f"(use another out_dir, or resume=False)"
        )
    old, new = saved.get("config", {}), policy.config.to_dict()
    diffs = [f"{k}: checkpoint {old.get(k)!r}, now {new.get(k)!r}"
             for k in sorted(set(old) | set(new)) if k != "device" and old.get(k) != new.get(k)]
    if diffs:
        raise CheckpointError(
            f"cannot resume from {ckpt}: the {policy.name!r} config differs: " + "; ".join(diffs)
        )


def _safetensors_bytes(tensors: Mapping[str, Tensor]) -> bytes:
    from safetensors.torch import save

    return save({k: v.detach().cpu().contiguous() for k, v in tensors.items()})


def load_policy(path: str | os.PathLike, *, use_ema: bool = True, device: str | torch.device | None = "cpu",
                config_overrides: Mapping[str, Any] | None = None, best: bool = True) -> tuple[Policy, Any]:
    """Policy (in eval mode) and normalisation state from a checkpoint written by :func:`train`.

    Args:
        path: a checkpoint folder, or a run's ``out_dir``: its best checkpoint
            (:func:`best_checkpoint`) when it has one and ``best`` is True, else its
            newest step checkpoint.
        use_ema: load the EMA weights when the checkpoint has them.
        device: where the policy goes (None = its config's device).
        config_overrides: inference-time config changes, e.g.
            ``{"n_action_steps": 1, "temporal_ensemble_m": 0.01}``.
        best: for a run folder, prefer the best checkpoint over the newest.

    Returns:
        ``(policy, normalization)`` where ``normalization`` is what the training
        normalizer's ``state_dict()`` returned (None if there was none).
    """
    path = Path(path)
    if not (path / "model.safetensors").is_file():
        found = (best_checkpoint(path) if best else None) or latest_checkpoint(path)
        if found is None:
            raise CheckpointNotFoundError(f"no wamlab checkpoint in {path}")
        path = found
    state, config, extra = load_checkpoint(path)
    if "policy" not in config:
        raise CheckpointError(f"{path} is not a wamlab training checkpoint (config has no 'policy')")
    rec = config["policy"]
    if not isinstance(rec, Mapping) or not isinstance(rec.get("name"), str) or not isinstance(rec.get("config"), Mapping):
        raise CorruptFileError(f"{path / 'config.json'}: 'policy' must be {{'name': str, 'config': {{...}}}}")
    try:
        cfg = policy_class(rec["name"]).config_class.from_dict(rec["config"])
    except ConfigError as exc:
        raise ConfigFileError(f"{path / 'config.json'}: 'policy' config: {exc}") from None
    changes = dict(config_overrides or {})
    if device is not None:
        changes["device"] = str(device)
    cfg = dataclasses.replace(cfg, **changes) if changes else cfg
    policy = make_policy(rec["name"], cfg)
    if use_ema and (path / EMA_FILE).is_file():
        from safetensors.torch import load_file

        state = load_file(os.fspath(path / EMA_FILE))
    sd = policy.state_dict()
    try:
        policy.load_state_dict({k: v.to(sd[k].dtype) if k in sd else v for k, v in state.items()})
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the {rec['name']!r} policy: {exc}") from None
    policy.eval()
    return policy, extra.get("normalization")


# ----------------------------------------------------------------------------------
# metrics


class _MetricsLog:
    """Append rows to metrics.jsonl / metrics.csv (rank 0).

    Rows are appended and flushed as they come (a crash loses at most a partial last
    line). The CSV header is the union of the keys seen: when a new key appears the CSV
    is rewritten atomically. On resume both files are rewritten (atomically) without
    the rows logged after the checkpoint's step.
    """

    def __init__(self, out_dir: Path, resume_step: int | None) -> None:
        self.jsonl, self.csv = out_dir / METRICS_JSONL, out_dir / METRICS_CSV
        self.rows: list[dict[str, Any]] = []
        self.fields: list[str] = []
        if resume_step is not None and self.jsonl.is_file():
            for line in self.jsonl.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a partial last line from a crash
                if row.get("step", 0) <= resume_step:
                    self.rows.append(row)
        for row in self.rows:
            self._add_fields(row)
        self._rewrite()

    def _add_fields(self, row: Mapping[str, Any]) -> bool:
        new = [k for k in row if k not in self.fields]
        self.fields += new
        return bool(new)

    def _rewrite(self) -> None:
        with atomic_write(self.jsonl, "w") as f:
            for row in self.rows:
                f.write(json.dumps(row) + "\n")
        self._rewrite_csv()

    def _rewrite_csv(self) -> None:
        with atomic_write(self.csv, "w") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, lineterminator="\n")
            w.writeheader()
            w.writerows(self.rows)

    def write(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        with open(self.jsonl, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        if self._add_fields(row):
            self._rewrite_csv()
        else:
            with open(self.csv, "a", encoding="utf-8", newline="") as f:
                csv.DictWriter(f, fieldnames=self.fields, lineterminator="\n").writerow(row)


# ----------------------------------------------------------------------------------
# validation

_VAL_SEED_TAG = 0x7A11DA7E  # mixed with config.seed: the RNG seed of every held-out evaluation


@dataclasses.dataclass
class _Plateau:
    """Early-stopping state: the best evaluation (lowest held-out loss), the loss of the
    last improving evaluation (``ref_val``), evaluations since then, and the curve."""

    best_val: float | None = None
    best_step: int | None = None
    ref_val: float | None = None
    since: int = 0
    curve: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def update(self, step: int, val: float, train_loss: float | None, min_delta: float) -> bool:
        """Record an evaluation; True when it is a new best (lowest loss so far)."""
        self.curve.append({"step": step, "train_loss": train_loss, "val_loss": val})
        if self.ref_val is None or val < self.ref_val - min_delta * abs(self.ref_val):
            self.ref_val, self.since = val, 0
        else:
            self.since += 1
        if self.best_val is None or val < self.best_val:
            self.best_val, self.best_step = val, step
            return True
        return False

    def exhausted(self, patience: int | None) -> bool:
        return patience is not None and bool(self.curve) and self.since >= patience

    def state_dict(self) -> dict[str, Any]:
        return {"best_val": self.best_val, "best_step": self.best_step, "ref_val": self.ref_val,
                "since": self.since, "curve": [dict(e) for e in self.curve]}

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> _Plateau:
        return cls(best_val=state["best_val"], best_step=state["best_step"], ref_val=state["ref_val"],
                   since=int(state["since"]), curve=[dict(e) for e in state["curve"]])


class _HeldOut:
    """The held-out set of a run: the first ``max_batches`` batches of ``batch_size``
    samples of ``dataset`` in index order (the last may be smaller), collated and
    normalised once (with a fixed RNG, in case the dataset or normaliser draws random
    numbers) and kept in CPU memory."""

    def __init__(self, dataset: Any, batch_size: int, max_batches: int, collate_fn: Any, norm_fn: Any,
                 seed: int, device: torch.device) -> None:
        try:
            n = len(dataset)
        except TypeError:
            raise ConfigError(f"val_dataset must be a map-style dataset with a length, got "
                              f"{type(dataset).__name__}") from None
        if n < 1:
            raise ConfigError("val_dataset is empty: hold out at least one sample, or set eval_every=0")
        self.dataset, self.collate_fn, self.norm_fn = dataset, collate_fn, norm_fn
        self.seed, self.device = seed, device
        stop = min(n, batch_size * max_batches)
        self.index = [list(range(i, min(i + batch_size, stop))) for i in range(0, stop, batch_size)]
        self._batches: list[tuple[Any, int]] | None = None

    def batches(self, policy: Policy) -> list[tuple[Any, int]]:
        if self._batches is None:
            out = []
            with _fixed_rng(mix_seed(self.seed, _VAL_SEED_TAG, 1), self.device):
                for idx in self.index:
                    batch = self.collate_fn([self.dataset[i] for i in idx])
                    if not out:
                        _check_val_batch(policy, batch)
                    out.append((self.norm_fn(batch) if self.norm_fn is not None else batch, len(idx)))
            self._batches = out
        return self._batches

    def loss(self, policy: Policy, ema: EMA | None, use_amp: bool, amp_dtype: torch.dtype) -> float:
        """Sample-weighted mean of ``policy.forward(batch)[0]`` over the held-out batches:
        eval mode, no gradients, EMA weights if ``ema``, every RNG seeded alike at every
        call; the policy's weights, mode and the caller's RNG states are restored."""
        batches = self.batches(policy)
        device = self.device
        saved = None
        if ema is not None:
            saved = {k: v.detach().clone() for k, v in policy.state_dict().items()}
            ema.copy_to(policy)
        was_training = policy.training
        policy.eval()
        total, count = 0.0, 0
        try:
            with _fixed_rng(mix_seed(self.seed, _VAL_SEED_TAG), device), torch.no_grad():
                for batch, size in batches:
                    with torch.autocast(device_type=device.type, dtype=amp_dtype, enabled=use_amp):
                        loss, _ = policy(_to_device(batch, device))
                    total += float(loss) * size
                    count += size
        finally:
            if saved is not None:
                policy.load_state_dict(saved)
            policy.train(was_training)
        return total / count


def _check_val_batch(policy: Policy, batch: Any) -> None:
    try:
        policy.check_batch(batch, training=True)
    except (KeyError, ValueError, TypeError) as exc:
        msg = exc.args[0] if len(exc.args) == 1 and isinstance(exc.args[0], str) else str(exc)
        try:
            err = type(exc)(f"val_dataset: {msg}")
        except Exception:  # an exception type that takes other arguments
            raise exc from None
        raise err from None


# ----------------------------------------------------------------------------------
# the loop


def _param_groups(policy: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for p in policy.parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    groups = [{"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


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
    policy: Policy,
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
        policy: any :class:`wamlab.policy.Policy`; moved to the training device.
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
    if not isinstance(policy, Policy):
        raise TypeError(f"train() needs a wamlab Policy, got {type(policy).__name__}")
    if normalizer is not None and not callable(getattr(normalizer, "state_dict", None)):
        raise TypeError("normalizer must have a state_dict() method")
    device = resolve_device(config.device if config.device is not None else policy.config.device)
    d, device = _setup_distributed(device)
    try:
        with _run_folder_lock(config.out_dir, main=d.main):
            if config.out_dir and d.main:
                remove_checkpoint_leftovers(config.out_dir)
            return _train(policy, dataset, config, normalizer, sampler, resume, device, d, t_call,
                          collate_fn or _collate, val_dataset, data_record)
    finally:
        if d.created:
            import torch.distributed as dist

            dist.destroy_process_group()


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
    from wamlab import keys

    ep = batch.get(keys.EPISODE_INDEX) if isinstance(batch, Mapping) else None
    if isinstance(ep, torch.Tensor) and ep.numel():
        eps = sorted({int(e) for e in ep.reshape(-1).tolist()})
        text += f", episodes {eps[:8]}{' ...' if len(eps) > 8 else ''} in this batch"
    return text


def _run_folder_lock(out_dir: str | os.PathLike | None, *, main: bool = True):
    """The run folder's :class:`~wamlab.lock.OutputLock` (nothing without a folder, or off
    the main rank: only rank 0 writes)."""
    if not out_dir or not main:
        return contextlib.nullcontext()
    from wamlab.lock import OutputLock

    return OutputLock(out_dir, what="wamlab train")


def remove_checkpoint_leftovers(out_dir: str | os.PathLike) -> list[Path]:
    """Remove what a kill during a checkpoint write leaves in ``<out_dir>/checkpoints``:
    ``.<name>.<hex>.tmpdir`` folders (never renamed into place) and ``.<name>.<hex>.old``
    folders (moved aside before their replacement; put back when the replacement is
    missing), and ``.<file>.<hex>.tmp`` files of interrupted atomic writes in ``out_dir``.
    Call it only while holding the run folder's lock. Returns what was removed."""
    import re
    import shutil

    out, removed = Path(out_dir), []
    ckdir = out / CHECKPOINTS
    pattern = re.compile(r"^\.(?P<name>.+)\.[0-9a-f]{8}\.(?P<kind>tmpdir|old|tmp)$")
    for folder in (ckdir, out):
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            m = pattern.match(p.name)
            if m is None or (folder is out and m["kind"] != "tmp"):
                continue
            target = folder / m["name"]
            if m["kind"] == "old" and p.is_dir() and not target.exists():
                os.replace(p, target)  # killed between the two renames of a replacement
                continue
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            removed.append(p)
    if removed:
        log.info("removed %d leftover(s) of interrupted checkpoint writes in %s", len(removed), out)
    return removed


def _train(policy, dataset, config, normalizer, sampler, resume, device, d: _Dist, t_call,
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
    held_out = (_HeldOut(val_dataset, config.batch_size, config.val_batches, collate_fn, norm_fn, config.seed,
                         device) if val_on else None)

    out = Path(config.out_dir) if config.out_dir else None
    if callable(getattr(policy, "prepare", None)) and (out is None or latest_checkpoint(out) is None):
        # data-dependent set-up before the first step (e.g. BeT's k-means action bins);
        # a resumed run restores it from the checkpoint's buffers instead
        policy.prepare(dataset, normalizer=normalizer)
    policy.to(device)
    optimizer = torch.optim.AdamW(_param_groups(policy, config.weight_decay), lr=config.lr,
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
    plateau, t_sum, t_count = _Plateau(), 0.0, 0  # t_*: this rank's training loss since the last evaluation
    if ckpt is not None:
        start, saved_plateau, (t_sum, t_count) = _restore(ckpt, policy, optimizer, scheduler, scaler, ema,
                                                          sampler, config, device, d)
        plateau = saved_plateau or plateau
        if out is not None and d.main:
            _prune_best(out, after=start)  # best checkpoints of steps after the resumed one are replayed
    else:
        _seed_all(mix_seed(config.seed, d.rank))
    stop = config.steps if config.max_steps_per_run is None else min(config.steps, start + config.max_steps_per_run)
    if val_on and plateau.exhausted(config.patience):
        stop = start  # the run already ended on a plateau

    model: nn.Module = policy
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        model = DDP(policy, device_ids=[device.index] if device.type == "cuda" else None,
                    find_unused_parameters=config.ddp_find_unused_parameters)

    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=_RankBatches(sampler, start, stop, config.batch_size, d.rank, d.world),
        num_workers=config.num_workers,
        collate_fn=collate_fn,
        pin_memory=device.type == "cuda",
        # the loader draws its worker base seed from this generator, not the global RNG
        generator=torch.Generator().manual_seed(mix_seed(config.seed, d.rank, start)),
    )
    logger = _MetricsLog(out, start if ckpt is not None else None) if (out is not None and d.main) else None
    from tqdm.auto import tqdm

    bar = tqdm(total=config.steps, initial=start, desc=f"train {policy.name}", dynamic_ncols=True,
               disable=not (config.progress and d.main))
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
            if step == start:
                policy.check_batch(batch, training=True)
            if norm_fn is not None:
                batch = norm_fn(batch)
            batch = _to_device(batch, device)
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
            if ema is not None:
                ema.update()
            step += 1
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
                ranks = _gather((value, t_sum, t_count), d)
                value = ranks[0][0]  # rank 0 decides, so every rank stops at the same step
                if not math.isfinite(value):
                    raise TrainingError(f"non-finite held-out loss {value} at step {step} "
                                        f"(held-out data: {_batch_source(val_dataset, None)})")
                n_train = sum(r[2] for r in ranks)
                train_loss = sum(r[1] for r in ranks) / n_train if n_train else None
                t_sum, t_count = 0.0, 0
                if plateau.update(step, value, train_loss, config.min_delta) and out is not None:
                    t1 = time.perf_counter()
                    _save_best(out, step, value, policy, ema, normalizer, config, d, data_record)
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
                rows = _gather(local, d)
                row: dict[str, float] = {"step": step, "epoch": step * global_batch / n, "lr": lr_now}
                for k in local:
                    row[k] = sum(r.get(k, 0.0) for r in rows) / len(rows)
                row["samples_per_s"] = window * global_batch / max(now - t_window, 1e-9)
                row.update(val_row)
                history.append(row)
                last_row = row
                if logger is not None:
                    logger.write(row)
                post = {"loss": f"{row.get('loss', float('nan')):.4g}", "lr": f"{lr_now:.2e}"}
                if plateau.best_val is not None:
                    post["best_val"] = f"{plateau.best_val:.4g}@{plateau.best_step}"
                bar.set_postfix(post)
                sums, window, grad_norm_sum, t_window = {}, 0, None, time.perf_counter()

            if out is not None and (
                (config.save_every and step % config.save_every == 0) or step == stop or stopping
            ):
                t1, c1 = time.perf_counter(), time.process_time()
                last_ckpt = _save(out, step, policy, optimizer, scheduler, scaler, ema, sampler,
                                  normalizer, config, last_row, d, device, plateau, (t_sum, t_count),
                                  data_record)
                t_save += time.perf_counter() - t1
                t_window += time.perf_counter() - t1
                cpu_aside += time.process_time() - c1
            if stopping:
                break
    finally:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    loop_cpu_s = time.process_time() - cpu_loop - cpu_aside
    _barrier(d)
    done = step - start
    if val_on and plateau.exhausted(config.patience):
        stop_reason = "plateau"
    else:
        stop_reason = "max_steps" if step >= config.steps else "max_steps_per_run"
    converged: bool | None = None
    if val_on and plateau.curve and config.patience is not None and stop_reason != "max_steps_per_run":
        converged = stop_reason == "plateau" or plateau.since >= config.patience
    best_path = (out / CHECKPOINTS / _best_name(plateau.best_step)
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
        from wamlab.io import save_json

        save_json(out / SUMMARY, result.summary_dict())
    return result


def _save_best(out: Path, step: int, value: float, policy: Policy, ema, normalizer, config: TrainConfig,
               d: _Dist, data_record: Mapping[str, Any] | None = None) -> Path | None:
    """Write the new best checkpoint ``checkpoints/best_<step>`` (rank 0)."""
    if not d.main:
        return None
    files = {EMA_FILE: _safetensors_bytes(ema.state_dict())} if ema is not None else None
    norm = normalizer.state_dict() if normalizer is not None else None
    extra = {"step": step, "world_size": d.world, "best_step": step, "best_val_loss": value, "normalization": norm}
    if data_record is not None:
        extra["data"] = dict(data_record)
    cfg = {"policy": _policy_record(policy), "train": config.to_dict()}
    return save_checkpoint(out / CHECKPOINTS / _best_name(step), policy.state_dict(), cfg, extra, extra_files=files)


def _save(out: Path, step: int, policy: Policy, optimizer, scheduler, scaler, ema, sampler, normalizer,
          config: TrainConfig, metrics: Mapping[str, float], d: _Dist, device: torch.device,
          plateau: _Plateau, train_window: tuple[float, int],
          data_record: Mapping[str, Any] | None = None) -> Path | None:
    # every rank's RNG and training-loss window, so each resumes its own stream
    ranks = _gather((_rng_state(device), train_window), d)
    if not d.main:
        return None
    state = {
        "step": step,
        "world_size": d.world,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict() if scaler is not None else None,
        "sampler": sampler.state_dict(),
        "rng": [r[0] for r in ranks],
        "plateau": plateau.state_dict(),
        "train_loss_window": [[float(r[1][0]), int(r[1][1])] for r in ranks],
    }
    buf = io.BytesIO()
    torch.save(state, buf)
    files = {TRAINING_STATE: buf.getvalue()}
    if ema is not None:
        files[EMA_FILE] = _safetensors_bytes(ema.state_dict())
    norm = normalizer.state_dict() if normalizer is not None else None
    extra = {"step": step, "world_size": d.world, "metrics": dict(metrics), "normalization": norm,
             "best_step": plateau.best_step, "best_val_loss": plateau.best_val}
    if data_record is not None:
        extra["data"] = dict(data_record)
    cfg = {"policy": _policy_record(policy), "train": config.to_dict()}
    path = save_checkpoint(out / CHECKPOINTS / _ckpt_name(step), policy.state_dict(), cfg, extra,
                           extra_files=files)
    _prune_best(out, keep=plateau.best_step)  # superseded best checkpoints
    if config.keep_checkpoints:
        import shutil

        olds = sorted(p for p in (out / CHECKPOINTS).iterdir()
                      if p.is_dir() and p.name.startswith("step_") and p.name[5:].isdigit())
        for p in olds[: -config.keep_checkpoints]:
            shutil.rmtree(p, ignore_errors=True)
    return path


def _restore(ckpt: Path, policy: Policy, optimizer, scheduler, scaler, ema, sampler, config: TrainConfig,
             device: torch.device, d: _Dist) -> tuple[int, _Plateau | None, tuple[float, int]]:
    """Load ``ckpt`` into the training objects; returns ``(step, plateau state or None,
    this rank's training-loss window since the last evaluation)``."""
    weights, cfg, extra = load_checkpoint(ckpt)
    if "policy" not in cfg:
        raise CheckpointError(f"cannot resume from {ckpt}: not a wamlab training checkpoint (no 'policy' in config.json)")
    _check_policy_matches(ckpt, cfg["policy"], policy)
    old_train = cfg.get("train", {})
    changed = [k for k, v in config.to_dict().items()
               if k not in _BENIGN_TRAIN_FIELDS and k in old_train and old_train[k] != v]
    if changed:
        log.warning("resuming %s with changed training settings %s: the run is not a continuation "
                    "of the original", ckpt, {k: (old_train[k], config.to_dict()[k]) for k in changed})
    try:
        policy.load_state_dict(weights)
    except RuntimeError as exc:
        raise CheckpointError(f"cannot resume from {ckpt}: weights do not fit the policy: {exc}") from None
    tf = ckpt / TRAINING_STATE
    if not tf.is_file():
        raise CheckpointNotFoundError(f"cannot resume from {ckpt}: {TRAINING_STATE} is missing")
    try:  # weights_only: tensors and plain containers only, never arbitrary pickled objects
        state = torch.load(tf, map_location="cpu", weights_only=True)
        if not isinstance(state, dict):
            raise TypeError(f"expected a dict, got {type(state).__name__}")
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler") is not None:
            scaler.load_state_dict(state["scaler"])
    except Exception as exc:  # truncated / foreign / unsafe pickles, missing entries
        raise CorruptFileError(f"cannot resume from {ckpt}: {tf} is corrupt or not a wamlab "
                               f"training state: {type(exc).__name__}: {exc}") from None
    if ema is not None:
        if (ckpt / EMA_FILE).is_file():
            from safetensors.torch import load_file

            try:
                ema_state = load_file(os.fspath(ckpt / EMA_FILE))
            except Exception as exc:  # safetensors raises its own types
                raise CorruptFileError(f"cannot resume from {ckpt}: {EMA_FILE} is corrupt: {exc}") from None
            ema.load_state_dict(ema_state)
        else:
            log.warning("%s has no EMA weights: EMA restarts from the current weights", ckpt)
    try:
        sampler.load_state_dict(state["sampler"])
        step = int(state["step"])
        rng = list(state["rng"])
        plateau = _Plateau.from_state(state["plateau"]) if state.get("plateau") is not None else None
        windows = [(float(w[0]), int(w[1])) for w in state.get("train_loss_window") or []]
    except Exception as exc:
        raise CorruptFileError(f"cannot resume from {ckpt}: {tf} lacks a valid sampler/step/rng/plateau "
                               f"entry: {type(exc).__name__}: {exc}") from None
    if len(rng) == d.world:
        _set_rng_state(rng[d.rank], device)
    else:
        log.warning("checkpoint was written by %d processes, resuming with %d: RNG streams are reseeded",
                    len(rng), d.world)
        _seed_all(mix_seed(config.seed, d.rank, step))
    window = windows[d.rank] if len(windows) == d.world else (0.0, 0)
    log.info("resumed %s at step %d", ckpt, step)
    return step, plateau, window


# ----------------------------------------------------------------------------------
# command line (``wamlab train``)

def _parse_value(text: str) -> Any:
    if text.lower() in ("none", "null"):
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _coerce(value: Any, current: Any, field: str) -> Any:
    """Turn a --set value into the type of the field it replaces (tuples from lists / "a,b")."""
    if isinstance(current, tuple):
        if isinstance(value, str):
            return tuple(v for v in value.split(",") if v)
        if isinstance(value, list):
            return tuple(value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, bool) and isinstance(value, str):
        raise ConfigError(f"--set {field}: expected true/false, got {value!r}")
    return value


def parse_overrides(items: Sequence[str], policy_fields: Mapping[str, Any], train_fields: Mapping[str, Any],
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``["lr=3e-4", "policy.hidden_dim=512", "train.seed=1"]`` -> (policy changes, train changes).

    A bare key goes to the policy config if it has that field, else to the train config
    (``device`` goes to both); values are JSON (``none`` = None) or plain strings.
    """
    pol: dict[str, Any] = {}
    trn: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, text = item.split("=", 1)
        key = key.strip()
        value = _parse_value(text.strip())
        scope, _, name = key.rpartition(".")
        if scope not in ("", "policy", "train"):
            raise ConfigError(f"--set {key}: prefix must be 'policy.' or 'train.'")
        targets = []
        if scope in ("", "policy") and name in policy_fields:
            targets.append((pol, policy_fields))
        if (scope == "train" or (scope == "" and (not targets or name == "device"))) and name in train_fields:
            targets.append((trn, train_fields))
        if not targets:
            raise ConfigError(
                f"--set {key}: no such field (policy: {', '.join(sorted(policy_fields))}; "
                f"train: {', '.join(sorted(train_fields))})"
            )
        for out, fields in targets:
            out[name] = _coerce(value, fields[name], key)
    return pol, trn


class _DatasetNotFound(DatasetError, FileNotFoundError):
    """The ``--data`` folder does not exist (raised before ``wamlab.data`` is imported)."""


def _data_module() -> Any:
    try:
        from wamlab.data import normalize, reader, windows

        windows.WindowDataset  # noqa: B018 - fail here if it is not there yet
    except (ImportError, AttributeError) as exc:
        raise RuntimeError(
            f"the dataset module is not available: cannot import wamlab.data.windows.WindowDataset ({exc}); "
            "`wamlab train` reads datasets through it"
        ) from None
    return reader, windows, normalize


def train_cli(model: str, data: str | os.PathLike, *, preset: str = "cpu", steps: int | None = None,
              out_dir: str | os.PathLike | None = None, overrides: Sequence[str] = ()) -> TrainResult:
    """What ``wamlab train MODEL --data DIR`` does, for every policy.

    1. The ``--set`` overrides are split into policy and train fields
       (:func:`parse_overrides`); the train config is ``TrainConfig`` with the train fields,
       ``steps`` and ``out_dir`` (default ``runs/<model>-<preset>``; an existing run there
       is resumed).
    2. The dataset's episodes are split into training and held-out episodes
       (``wamlab.prepare.split_episodes``: ``val_fraction`` of them, at least one when
       ``val_fraction > 0`` and there are two or more, drawn from ``seed``).
    3. The policy's prepare hook (``wamlab.prepare.prepare_data``: its ``prepare_data``
       classmethod, else ``wamlab.prepare.default_prepare``) builds the config (the preset,
       the fields the model takes from the data and from its cached artifacts, then the
       overrides), the policy (initial weights drawn from the run's seed, so that two runs
       of the same command, or a run killed before its first checkpoint and restarted, are
       the same run), the training and held-out datasets, the normalizer (saved with every
       checkpoint) and the collate function; what it derives from the data (frozen-encoder
       features, latent targets, statistics) is cached by ``wamlab.cache`` and reused by the
       next run.
    4. :func:`train` runs on the training dataset with the held-out one as ``val_dataset``.
    """
    from wamlab.bounds import check_device, check_out_outside, path_errors

    data = Path(data)
    if not data.exists():
        raise _DatasetNotFound("dataset folder not found", file=data)
    if not data.is_dir():
        raise DatasetError("is a file, not a dataset folder (--data takes the folder that holds "
                           "meta/info.json)", file=data)
    cls = policy_class(model)
    base = cls.config_class.from_preset(preset)
    pol_over, trn_over = parse_overrides(
        overrides, {f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
        {f.name: getattr(TrainConfig(), f.name) for f in dataclasses.fields(TrainConfig)},
    )
    for over in (pol_over, trn_over):
        if "device" in over:
            check_device(over["device"], "--set device")
    reader, _windows, _normalize = _data_module()
    from wamlab import prepare

    out = Path(out_dir) if out_dir is not None else Path("runs") / f"{model}-{preset}"
    check_out_outside(out, {"--data": data})
    tc = {"out_dir": os.fspath(out), **trn_over}
    if steps is not None:
        tc["steps"] = steps
    config = TrainConfig(**tc)
    with path_errors(""), _run_folder_lock(out, main=_main_rank()):
        return _train_cli_locked(model, data, preset, cls, pol_over, config, out, reader, prepare)


def _main_rank() -> bool:
    """Whether this process is rank 0 of a ``torchrun`` launch (or not launched by it)."""
    try:
        return int(os.environ.get("RANK", "0")) == 0
    except ValueError:
        return True


def _train_cli_locked(model: str, data: Path, preset: str, cls: Any, pol_over: dict[str, Any],
                      config: TrainConfig, out: Path, reader: Any, prepare: Any) -> TrainResult:
    ds = reader.WamDataset(data)
    chunk = pol_over.get("chunk_size")
    if isinstance(chunk, int) and not isinstance(chunk, bool) and ds.num_episodes:
        longest = int(np.max(ds.episode_lengths))
        if chunk > longest:
            raise ConfigError(f"--set chunk_size={chunk}: longer than the longest episode of {data} "
                              f"({longest} frames); at most {longest}")
    data_record = {"root": os.fspath(data), "image_hw": {
        k: [int(s.shape[0]), int(s.shape[1])] for k, s in ds.features.items() if s.is_image or s.is_video}}
    train_eps, val_eps = prepare.split_episodes(ds.num_episodes, config.val_fraction, config.seed)

    def build_policy(cfg: Any) -> Policy:
        _seed_all(mix_seed(config.seed, 0xC0FFEE))
        return make_policy(model, cfg)

    request = prepare.PrepareRequest(policy_class=cls, root=data, dataset=ds, preset=preset, overrides=pol_over,
                                     train_episodes=train_eps, val_episodes=val_eps, build_policy=build_policy,
                                     progress=config.progress)
    prep = prepare.prepare_data(request)
    policy, cfg = prep.policy, prep.policy.config
    if len(prep.train) == 0:
        raise DatasetError("the dataset has no training windows", file=data)
    held = f"{len(prep.val)} held-out windows of {len(val_eps)} episode(s)" if prep.val is not None else "none held out"
    print(f"wamlab train: {model} ({preset}, {policy.num_parameters():,} parameters) on {data} "
          f"({len(prep.train)} windows of {len(train_eps)} episode(s), {held}; cameras {list(cfg.cameras)}, "
          f"state {cfg.state_dim}, action {cfg.action_dim}) -> {out}")
    result = train(policy, prep.train, config, normalizer=prep.normalizer, collate_fn=prep.collate_fn,
                   val_dataset=prep.val, data_record=data_record)
    loss = result.metrics.get("loss")
    print(f"wamlab train: step {result.step}/{config.steps}"
          + (f", loss {loss:.4g}" if loss is not None else "")
          + (f", checkpoint {result.checkpoint}" if result.checkpoint else ""))
    return result
