"""Atomic file writes, JSON, and checkpoints (safetensors + JSON config).

Every file wamlab writes goes through :func:`atomic_write`: the bytes go to a temp
file in the destination's directory, are flushed and fsync'ed, and the temp file is
``os.replace``'d onto the destination (atomic on POSIX and Windows within a file
system). A reader therefore sees either the old file or the complete new one; if the
writer raises, the temp file is removed and any existing file is left untouched.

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
state of a training checkpoint, ``wamlab.train``) passes ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import torch

# the checkpoint family of wamlab.errors (re-exported here, where they were first defined)
from wamlab.errors import CheckpointError, CheckpointNotFoundError, ConfigError, CorruptFileError

__all__ = [
    "CheckpointError",
    "CheckpointExistsError",
    "CheckpointNotFoundError",
    "CorruptFileError",
    "atomic_write",
    "load_checkpoint",
    "load_json",
    "save_checkpoint",
    "save_json",
]

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
EXTRA_FILE = "extra.json"
_META_CONFIG = "wamlab.config"
_META_EXTRA = "wamlab.extra"
_RESERVED = (MODEL_FILE, CONFIG_FILE, EXTRA_FILE)

PathLike = str | os.PathLike


class CheckpointExistsError(CheckpointError, FileExistsError):
    """The target of a checkpoint save exists and is not a checkpoint (so it is not replaced)."""


# ----------------------------------------------------------------------------------
# atomic writes


def _temp_name(path: Path, kind: str) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.{kind}")


def _fsync_dir(directory: Path) -> None:
    """fsync a directory so a rename in it survives a crash (best effort, POSIX only)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: PathLike, mode: str = "wb", *, encoding: str = "utf-8") -> Iterator[IO]:
    """Open a temp file for writing that replaces ``path`` only on success.

    Args:
        path: destination file. Missing parent directories are created.
        mode: ``"wb"`` (binary, default) or ``"w"`` / ``"wt"`` (text).
        encoding: text encoding for text modes.

    Yields:
        The open file object. On normal exit it is flushed, fsync'ed, closed and
        ``os.replace``'d onto ``path`` (new files get the usual umask permissions).
        If the block raises, the temp file is deleted, ``path`` is untouched and the
        exception propagates.
    """
    if mode not in ("wb", "w", "wt"):
        raise ValueError(f"mode must be 'wb', 'w' or 'wt', got {mode!r}")
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"cannot atomically write a file over directory {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_name(path, "tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
    try:
        try:
            f = open(fd, mode, encoding=None if "b" in mode else encoding)
        except BaseException:
            os.close(fd)
            raise
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


# ----------------------------------------------------------------------------------
# JSON


def _json_default(obj: Any) -> Any:
    """Convert the non-JSON types wamlab commonly saves (paths, numpy, tensors, dataclasses)."""
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().tolist()
    if isinstance(obj, set | frozenset):
        return sorted(obj)
    if type(obj).__module__ == "numpy":  # numpy scalars and arrays, without importing numpy
        return obj.tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def _dumps(obj: Any, what: str, allow_nan: bool = False, sort_keys: bool = False) -> str:
    try:
        return json.dumps(obj, indent=2, default=_json_default, allow_nan=allow_nan,
                          sort_keys=sort_keys) + "\n"
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{what} is not JSON serializable: {exc}") from exc


def save_json(path: PathLike, obj: Any, *, allow_nan: bool = False) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically.

    Paths, dataclasses, tensors, sets and numpy values are converted. By default the
    output is strict JSON (NaN / inf raise ValueError, since browsers' ``JSON.parse``
    rejects them); ``allow_nan=True`` writes Python's ``NaN`` / ``Infinity`` tokens.
    Serialisation happens before anything is written, so an unserialisable ``obj``
    leaves ``path`` untouched.
    """
    text = _dumps(obj, f"object for {path}", allow_nan)
    with atomic_write(path, "w") as f:
        f.write(text)


def load_json(path: PathLike) -> Any:
    """Read JSON from ``path``; missing -> CheckpointNotFoundError, bad -> CorruptFileError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise CheckpointNotFoundError(f"JSON file not found: {path}") from exc
    except UnicodeDecodeError as exc:
        raise CorruptFileError(f"JSON file {path} is not valid UTF-8: {exc}") from exc
    except IsADirectoryError as exc:
        raise CorruptFileError(f"JSON file {path} is a directory") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CorruptFileError(f"JSON file {path} is corrupt: {exc}") from exc
    except ValueError as exc:  # e.g. integers too long to convert (a hostile or broken file)
        raise CorruptFileError(f"JSON file {path} is corrupt: {exc}") from exc
    except RecursionError as exc:  # nested too deeply
        raise CorruptFileError(f"JSON file {path} is nested too deeply: {exc}") from exc


# ----------------------------------------------------------------------------------
# checkpoints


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
    config_text = _dumps(config, "config", sort_keys=True)
    extra_text = _dumps(extra, "extra", sort_keys=True) if extra is not None else None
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
    from safetensors.torch import save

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

    tmp_dir = _temp_name(path, "tmpdir")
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
        old = _temp_name(target, "old")
        os.replace(target, old)
    try:
        os.replace(new, target)
    except BaseException:
        if old is not None:
            os.replace(old, target)
        raise
    _fsync_dir(target.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _read_safetensors(path: Path, device: str | torch.device) -> tuple[dict, dict[str, str]]:
    from safetensors import safe_open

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
