"""Atomic file writes and JSON.

Every file wamlab writes goes through :func:`atomic_write`: the bytes go to a temp
file in the destination's directory, are flushed and fsync'ed, and the temp file is
``os.replace``'d onto the destination (atomic on POSIX and Windows within a file
system). A reader therefore sees either the old file or the complete new one; if the
writer raises, the temp file is removed and any existing file is left untouched.

Checkpoints (safetensors + a JSON config) are written with these by
:mod:`wamlab.checkpoint`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import torch

# the checkpoint family of wamlab.errors (re-exported here, where they were first defined)
from wamlab.errors import CheckpointError, CheckpointNotFoundError, ConfigError, CorruptFileError

__all__ = [
    "CheckpointError",
    "CheckpointNotFoundError",
    "CorruptFileError",
    "atomic_write",
    "dumps_json",
    "fsync_dir",
    "load_json",
    "save_json",
    "temp_name",
]

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------------
# atomic writes


def temp_name(path: Path, kind: str) -> Path:
    """A fresh hidden name beside ``path``: ``.<name>.<8 hex>.<kind>``."""
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.{kind}")


def fsync_dir(directory: Path) -> None:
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
    tmp = temp_name(path, "tmp")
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
    fsync_dir(path.parent)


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


def plain(obj: Any) -> Any:
    """``obj`` as JSON-ready data: mappings with string keys, lists and tuples as lists, and
    every other value a plain JSON value or converted as :func:`save_json` converts it (paths
    as strings, numpy and tensor values as numbers or lists, dataclasses as dicts)."""
    if isinstance(obj, Mapping):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if obj is None or isinstance(obj, str | int | float | bool):
        return obj
    return plain(_json_default(obj))


def dumps_json(obj: Any, what: str, allow_nan: bool = False, sort_keys: bool = False) -> str:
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
    text = dumps_json(obj, f"object for {path}", allow_nan)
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
