"""Checkpoints: the file format, the checkpoints of a training run, and loading a policy.

Checkpoints (DESIGN.md, "Checkpoints are safetensors + a JSON config") come in two
layouts, chosen by the path given to :func:`save_checkpoint`:

* **directory** (any path not ending in ``.safetensors``)::

      <dir>/model.safetensors   tensors only (metadata ``{"format": "pt"}``): the file is a
                                function of the weights, byte for byte
      <dir>/config.json         the model config (sorted keys)
      <dir>/extra.json          JSON-able extras (step, metrics, ...), if given (sorted keys)
      <dir>/<name>              any ``extra_files`` (e.g. optimizer.pt), if given

  Everything is written into a temp directory beside ``<dir>``, which is then renamed
  onto ``<dir>``; an old ``<dir>`` is first moved aside and deleted only after the new
  one is in place (if the final rename fails, the old one is moved back).

* **single file** (``<name>.safetensors``): one self-contained file, config and extra
  stored as JSON strings (sorted keys) in the safetensors header metadata, the metadata
  entries in sorted order (safetensors itself writes them in hash order); written atomically.

Checkpoints written before the directory layout dropped its header metadata still load:
a directory's config and extra are always read from its JSON files.

:func:`load_checkpoint` reads either layout and raises :class:`CheckpointNotFoundError`
(a ``FileNotFoundError``) or :class:`CorruptFileError` (a ``ValueError``) naming the
offending file; both are :class:`wamlab.errors.CheckpointError` (a ``WamlabError``).

Safe loading: tensors are read with ``safetensors`` only (no pickle), configs and extras
are JSON (data, never evaluated code); the one ``torch.load`` of wamlab (the optimizer
state of a training checkpoint, below) passes ``weights_only=True``.

**Training runs** (:func:`wamlab.train.train`) keep their checkpoints under
``<out_dir>/checkpoints/``: ``step_XXXXXXXX/`` every ``save_every`` steps and at the end,
each written atomically by :func:`save_checkpoint`::

    model.safetensors     the policy's weights
    config.json           {"policy": {"name", "config"}, "train": TrainConfig}
    extra.json            step, world size, last metrics, "normalization": the
                          normalizer's state_dict() (None without a normalizer),
                          "best_step" / "best_val_loss" (None without validation),
                          "data": facts about the training data (when given),
                          "frozen_encoders": the cache folders of the frozen encoders
                          the policy reads (``wamlab.encoders.registry``; loading pins them)
    ema.safetensors       EMA weights (when ema_decay is set)
    training_state.pt     optimizer, scheduler, grad scaler, sampler state, the
                          RNG states (torch, CUDA, Python, NumPy) of every rank and
                          the plateau state (wamlab.validation.Plateau)

and ``best_XXXXXXXX/`` (weights, EMA, config, extra; no training state) for the evaluation
with the lowest held-out loss. :func:`latest_checkpoint` finds the newest step checkpoint
(what a resume continues from), :func:`best_checkpoint` the best one, and
:func:`load_policy` loads a policy from either (the best by default).
:func:`restore_training_checkpoint` puts a step checkpoint back into the training objects
and refuses a checkpoint of another policy or of another policy config.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save
from torch import Tensor

from wamlab.distributed import Dist, gather
from wamlab.errors import (
    CheckpointError,
    CheckpointNotFoundError,
    ConfigError,
    ConfigFileError,
    CorruptFileError,
)
from wamlab.io import atomic_write, dumps_json, fsync_dir, load_json, temp_name
from wamlab.policy import Policy, make_policy, policy_class
from wamlab.rng import mix_seed, rng_state, seed_all, set_rng_state
from wamlab.validation import Plateau

if TYPE_CHECKING:
    from wamlab.train import TrainConfig

__all__ = [
    "BEST_PREFIX",
    "CHECKPOINTS",
    "CheckpointExistsError",
    "EMA_FILE",
    "TRAINING_STATE",
    "best_checkpoint",
    "latest_checkpoint",
    "load_checkpoint",
    "load_policy",
    "remove_checkpoint_leftovers",
    "restore_training_checkpoint",
    "save_best_checkpoint",
    "save_checkpoint",
    "save_training_checkpoint",
]

log = logging.getLogger("wamlab.train")

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
EXTRA_FILE = "extra.json"
_META_CONFIG = "wamlab.config"
_META_EXTRA = "wamlab.extra"
_RESERVED = (MODEL_FILE, CONFIG_FILE, EXTRA_FILE)

CHECKPOINTS = "checkpoints"
TRAINING_STATE = "training_state.pt"
EMA_FILE = "ema.safetensors"
BEST_PREFIX = "best_"

# TrainConfig fields whose change on resume is expected (no warning)
_BENIGN_TRAIN_FIELDS = {"steps", "log_every", "save_every", "out_dir", "device", "num_workers",
                        "progress", "max_steps_per_run", "keep_checkpoints", "ddp_find_unused_parameters",
                        "patience", "tensorboard"}

PathLike = str | os.PathLike


class CheckpointExistsError(CheckpointError, FileExistsError):
    """The target of a checkpoint save exists and is not a checkpoint (so it is not replaced)."""


# ----------------------------------------------------------------------------------
# the file format


def _prepare_tensors(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU tensors; storage shared between entries (tied weights)
    is cloned, since safetensors refuses aliased tensors."""
    if not isinstance(state_dict, Mapping):
        raise CheckpointError(
            f"state_dict must be a mapping of str -> Tensor, got {type(state_dict).__name__}"
        )
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for key, value in state_dict.items():
        if not isinstance(key, str):
            raise CheckpointError(f"state_dict keys must be str, got {key!r}")
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"state_dict[{key!r}] must be a Tensor, got {type(value).__name__}")
        t = value.detach().to("cpu").contiguous()
        ptr = t.untyped_storage().data_ptr()
        if t.numel() > 0 and ptr in seen:
            t = t.clone()
        elif t.numel() > 0:
            seen.add(ptr)
        out[key] = t
    return out


def _checkpoint_payload(
    state_dict: Mapping[str, torch.Tensor], config: dict, extra: dict | None
) -> tuple[dict[str, torch.Tensor], str, str | None]:
    if not isinstance(config, dict):
        raise CheckpointError(f"config must be a dict, got {type(config).__name__}")
    if extra is not None and not isinstance(extra, dict):
        raise CheckpointError(f"extra must be a dict or None, got {type(extra).__name__}")
    config_text = dumps_json(config, "config", sort_keys=True)
    extra_text = dumps_json(extra, "extra", sort_keys=True) if extra is not None else None
    return _prepare_tensors(state_dict), config_text, extra_text


def _sorted_header(data: bytes) -> bytes:
    """The safetensors bytes ``data`` with its ``__metadata__`` entries in sorted key order
    (safetensors serialises them from a hash map, in an order that varies between runs)."""
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    meta = header.get("__metadata__")
    if not isinstance(meta, dict) or len(meta) < 2:
        return data
    header["__metadata__"] = dict(sorted(meta.items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * (-len(text) % 8)  # keep the tensor data 8-byte aligned, as safetensors does
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def _write_safetensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict) -> None:
    data = _sorted_header(save(tensors, metadata=metadata))
    with atomic_write(path, "wb") as f:
        f.write(data)


def save_checkpoint(
    dir_or_path: PathLike,
    state_dict: Mapping[str, torch.Tensor],
    config: dict,
    extra: dict | None = None,
    *,
    extra_files: Mapping[str, bytes] | None = None,
) -> Path:
    """Save tensors + config (+ extras) atomically; returns the checkpoint path.

    Args:
        dir_or_path: a directory (the directory layout, see the module docstring) or a
            ``*.safetensors`` file (the single-file layout). An existing directory is
            replaced only if it is empty or holds a ``model.safetensors`` (so a wrong
            path cannot wipe an unrelated folder).
        state_dict: str -> Tensor (any device; saved from CPU, tied weights duplicated).
        config: JSON-serialisable dict, e.g. ``dataclasses.asdict(model_config)``.
        extra: optional JSON-serialisable dict (training step, metrics, norm stats).
        extra_files: directory layout only: more files written into the same atomic
            directory, name -> bytes (e.g. a ``torch.save``'d optimizer state).

    Raises:
        ValueError: a non-serialisable config/extra or a non-tensor value (nothing is
            written); FileExistsError: the target exists and is not a checkpoint.
    """
    path = Path(dir_or_path)
    tensors, config_text, extra_text = _checkpoint_payload(state_dict, config, extra)

    if path.suffix == ".safetensors":
        metadata = {_META_CONFIG: config_text}
        if extra_text is not None:
            metadata[_META_EXTRA] = extra_text
        if extra_files:
            raise CheckpointError("extra_files needs the directory layout, not a .safetensors path")
        _write_safetensors(path, tensors, metadata)
        return path

    extra_files = dict(extra_files or {})
    for name, blob in extra_files.items():
        if name in _RESERVED or Path(name).name != name or name.startswith("."):
            raise CheckpointError(
                f"extra_files name {name!r} must be a plain file name other than {_RESERVED}"
            )
        if not isinstance(blob, bytes | bytearray | memoryview):
            raise CheckpointError(f"extra_files[{name!r}] must be bytes, got {type(blob).__name__}")
    if path.exists():
        if not path.is_dir():
            raise CheckpointExistsError(f"checkpoint directory {path} exists and is not a directory")
        if any(path.iterdir()) and not (path / MODEL_FILE).is_file():
            raise CheckpointExistsError(
                f"refusing to replace {path}: it is not empty and has no {MODEL_FILE}"
            )
    path.parent.mkdir(parents=True, exist_ok=True)

    tmp_dir = temp_name(path, "tmpdir")
    tmp_dir.mkdir()
    try:
        _write_safetensors(tmp_dir / MODEL_FILE, tensors, {"format": "pt"})
        with atomic_write(tmp_dir / CONFIG_FILE, "w") as f:
            f.write(config_text)
        if extra_text is not None:
            with atomic_write(tmp_dir / EXTRA_FILE, "w") as f:
                f.write(extra_text)
        for name, blob in extra_files.items():
            with atomic_write(tmp_dir / name, "wb") as f:
                f.write(blob)
        _swap_in_directory(tmp_dir, path)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    return path


def _swap_in_directory(new: Path, target: Path) -> None:
    """Rename ``new`` onto ``target``, keeping the old ``target`` until that succeeded."""
    old = None
    if target.exists():
        old = temp_name(target, "old")
        os.replace(target, old)
    try:
        os.replace(new, target)
    except BaseException:
        if old is not None:
            os.replace(old, target)
        raise
    fsync_dir(target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _read_safetensors(path: Path, device: str | torch.device) -> tuple[dict, dict[str, str]]:
    if not path.is_file():
        raise CheckpointNotFoundError(f"checkpoint file not found: {path}")
    try:
        with safe_open(os.fspath(path), framework="pt", device=str(device)) as f:
            metadata = dict(f.metadata() or {})
            tensors = {key: f.get_tensor(key) for key in f.keys()}
    except Exception as exc:  # safetensors raises its own error types (and OSError)
        raise CorruptFileError(
            f"checkpoint file {path} is corrupt or not safetensors: {exc}"
        ) from exc
    return tensors, metadata


def _parse_meta(text: str, path: Path, key: str) -> dict:
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise CorruptFileError(f"metadata {key!r} of {path} is corrupt: {exc}") from exc
    if not isinstance(value, dict):
        raise CorruptFileError(f"metadata {key!r} of {path} must be a JSON object")
    return value


def _load_json_dict(path: Path) -> dict:
    value = load_json(path)
    if not isinstance(value, dict):
        raise CorruptFileError(f"{path} must hold a JSON object, got {type(value).__name__}")
    return value


def load_checkpoint(
    path: PathLike, *, device: str | torch.device = "cpu"
) -> tuple[dict[str, torch.Tensor], dict, dict]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: a checkpoint directory, or a ``.safetensors`` file. For a file, config and
            extra come from its metadata, else from a ``config.json`` / ``extra.json``
            beside it (so ``<dir>/model.safetensors`` and foreign files with a
            sidecar config work too).
        device: where the tensors are loaded.

    Returns:
        ``(state_dict, config, extra)``; ``extra`` is ``{}`` when none was saved.

    Raises:
        CheckpointNotFoundError (FileNotFoundError): the path or a required file is
            missing; the message names it.
        CorruptFileError (ValueError): a file cannot be parsed; the message names it.
    """
    path = Path(path)
    if path.is_dir():
        tensors, _ = _read_safetensors(path / MODEL_FILE, device)
        config_path = path / CONFIG_FILE
        if not config_path.is_file():
            raise CheckpointNotFoundError(f"checkpoint config not found: {config_path}")
        config = _load_json_dict(config_path)
        extra_path = path / EXTRA_FILE
        extra = _load_json_dict(extra_path) if extra_path.is_file() else {}
        return tensors, config, extra

    if not path.exists():
        raise CheckpointNotFoundError(f"checkpoint not found: {path}")
    tensors, metadata = _read_safetensors(path, device)
    if _META_CONFIG in metadata:
        config = _parse_meta(metadata[_META_CONFIG], path, _META_CONFIG)
    elif (path.parent / CONFIG_FILE).is_file():
        config = _load_json_dict(path.parent / CONFIG_FILE)
    else:
        raise CheckpointNotFoundError(
            f"checkpoint {path} has no wamlab config in its metadata and no {CONFIG_FILE} beside it"
        )
    if _META_EXTRA in metadata:
        extra = _parse_meta(metadata[_META_EXTRA], path, _META_EXTRA)
    elif (path.parent / EXTRA_FILE).is_file():
        extra = _load_json_dict(path.parent / EXTRA_FILE)
    else:
        extra = {}
    return tensors, config, extra


# ----------------------------------------------------------------------------------
# the checkpoints of a training run


def step_checkpoint_name(step: int) -> str:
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


def best_checkpoint_name(step: int) -> str:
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
        extra = load_json(latest / "extra.json") if (latest / "extra.json").is_file() else {}
        step = extra.get("best_step") if isinstance(extra, Mapping) else None
        if not isinstance(step, int):
            return None
        path = out_dir / CHECKPOINTS / best_checkpoint_name(step)
        return path if (path / "model.safetensors").is_file() else None
    found = [p for _, p in _best_dirs(out_dir) if (p / "model.safetensors").is_file()]
    return found[-1] if found else None


def prune_best_checkpoints(out_dir: Path, keep: int | None = None, after: int | None = None) -> None:
    """Remove the ``best_*`` folders other than ``best_<keep>`` (``after`` given: only
    those of steps after ``after``)."""
    for step, path in _best_dirs(out_dir):
        if (after is not None and step > after) or (after is None and step != keep):
            shutil.rmtree(path, ignore_errors=True)


def remove_checkpoint_leftovers(out_dir: str | os.PathLike) -> list[Path]:
    """Remove what a kill during a checkpoint write leaves in ``<out_dir>/checkpoints``:
    ``.<name>.<hex>.tmpdir`` folders (never renamed into place) and ``.<name>.<hex>.old``
    folders (moved aside before their replacement; put back when the replacement is
    missing), and ``.<file>.<hex>.tmp`` files of interrupted atomic writes in ``out_dir``.
    Call it only while holding the run folder's lock. Returns what was removed."""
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
    if extra.get("frozen_encoders"):
        # lazy: a cycle (the registry saves its checkpoints here)
        from wamlab.encoders import registry

        registry.pin_encoders(extra["frozen_encoders"], where=str(path))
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
        state = load_file(os.fspath(path / EMA_FILE))
    sd = policy.state_dict()
    try:
        policy.load_state_dict({k: v.to(sd[k].dtype) if k in sd else v for k, v in state.items()})
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: the weights do not fit the {rec['name']!r} policy: {exc}") from None
    policy.eval()
    return policy, extra.get("normalization")


def _frozen_encoders(policy: Policy) -> dict[str, Any]:
    """``{"frozen_encoders": {...}}``: the cache folders of the frozen encoders ``policy`` reads
    (``Policy.frozen_encoders``) that are built, as ``get_encoder`` loads them here;
    :func:`load_policy` pins them."""
    declared = getattr(policy, "frozen_encoders", None)  # a module of the loop's contract need not say
    encoders = declared() if declared is not None else ()
    if not encoders:
        return {}
    # lazy: a cycle (the registry saves its checkpoints here)
    from wamlab.encoders import registry

    record = registry.encoder_record(encoders)
    return {"frozen_encoders": record} if record else {}


def save_best_checkpoint(out: Path, step: int, value: float, policy: Policy, ema, normalizer, config: TrainConfig,
               d: Dist, data_record: Mapping[str, Any] | None = None) -> Path | None:
    """Write the new best checkpoint ``checkpoints/best_<step>`` (rank 0)."""
    if not d.main:
        return None
    files = {EMA_FILE: _safetensors_bytes(ema.state_dict())} if ema is not None else None
    norm = normalizer.state_dict() if normalizer is not None else None
    extra = {"step": step, "world_size": d.world, "best_step": step, "best_val_loss": value, "normalization": norm,
             **_frozen_encoders(policy)}
    if data_record is not None:
        extra["data"] = dict(data_record)
    cfg = {"policy": _policy_record(policy), "train": config.to_dict()}
    return save_checkpoint(out / CHECKPOINTS / best_checkpoint_name(step), policy.state_dict(), cfg, extra, extra_files=files)


def save_training_checkpoint(out: Path, step: int, policy: Policy, optimizer, scheduler, scaler, ema, sampler, normalizer,
          config: TrainConfig, metrics: Mapping[str, float], d: Dist, device: torch.device,
          plateau: Plateau, train_window: tuple[float, int],
          data_record: Mapping[str, Any] | None = None) -> Path | None:
    # every rank's RNG and training-loss window, so each resumes its own stream
    ranks = gather((rng_state(device), train_window), d)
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
             "best_step": plateau.best_step, "best_val_loss": plateau.best_val, **_frozen_encoders(policy)}
    if data_record is not None:
        extra["data"] = dict(data_record)
    cfg = {"policy": _policy_record(policy), "train": config.to_dict()}
    path = save_checkpoint(out / CHECKPOINTS / step_checkpoint_name(step), policy.state_dict(), cfg, extra,
                           extra_files=files)
    prune_best_checkpoints(out, keep=plateau.best_step)  # superseded best checkpoints
    if config.keep_checkpoints:
        olds = sorted(p for p in (out / CHECKPOINTS).iterdir()
                      if p.is_dir() and p.name.startswith("step_") and p.name[5:].isdigit())
        for p in olds[: -config.keep_checkpoints]:
            shutil.rmtree(p, ignore_errors=True)
    return path


def restore_training_checkpoint(ckpt: Path, policy: Policy, optimizer, scheduler, scaler, ema, sampler, config: TrainConfig,
             device: torch.device, d: Dist) -> tuple[int, Plateau | None, tuple[float, int]]:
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
        plateau = Plateau.from_state(state["plateau"]) if state.get("plateau") is not None else None
        windows = [(float(w[0]), int(w[1])) for w in state.get("train_loss_window") or []]
    except Exception as exc:
        raise CorruptFileError(f"cannot resume from {ckpt}: {tf} lacks a valid sampler/step/rng/plateau "
                               f"entry: {type(exc).__name__}: {exc}") from None
    if len(rng) == d.world:
        set_rng_state(rng[d.rank], device)
    else:
        log.warning("checkpoint was written by %d processes, resuming with %d: RNG streams are reseeded",
                    len(rng), d.world)
        seed_all(mix_seed(config.seed, d.rank, step))
    window = windows[d.rank] if len(windows) == d.world else (0.0, 0)
    log.info("resumed %s at step %d", ckpt, step)
    return step, plateau, window
