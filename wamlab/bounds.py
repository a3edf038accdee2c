"""Checks of command-line inputs that are not one module's business: devices, process
counts, output paths, and OS errors on paths turned into one-line :class:`WamlabError`.

* :func:`check_device` -- ``None`` / ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` with an
  existing device ``N`` (and ``"mps"`` where it is available); anything else is a
  :class:`~wamlab.errors.ConfigError` naming the argument, what is there instead.
* :func:`cpu_cores` -- the cores this process may run on (its affinity mask).
* :func:`check_out_outside` -- an output folder equal to, or inside, an input folder.
* :func:`path_errors` -- a context manager turning an ``OSError`` about a path (file
  exists, name too long, not a folder, permission) into a ``ConfigError`` naming it.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator
from pathlib import Path

from wamlab.errors import ConfigError, WamlabError

__all__ = ["check_device", "check_out_outside", "cpu_cores", "describe_os_error", "path_errors"]


def cpu_cores() -> int:
    """CPU cores this process may use (``os.sched_getaffinity``, else ``os.cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def check_device(device, what: str = "--device") -> str | None:
    """``device`` if it names a device of this machine (returned as given); else a ConfigError.

    Accepted: None or ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:N"``
    for an existing GPU ``N``, ``"mps"`` when PyTorch has it, and ``torch.device`` objects of
    those kinds.
    """
    if device is None or (isinstance(device, str) and device.strip().lower() == "auto"):
        return device
    import torch  # lazy: only a device name needs torch; the CLI's error path imports this module

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"{what} {device!r}: not a device (use cpu, cuda, cuda:N or auto)") from None
    if dev.type == "cpu":
        return device
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{what} {device!r}: CUDA is not available on this machine (use cpu)")
        count = torch.cuda.device_count()
        if dev.index is not None and not 0 <= dev.index < count:
            raise ConfigError(f"{what} {device!r}: this machine has {count} CUDA device(s), "
                              f"cuda:0..cuda:{count - 1}")
        return device
    if dev.type == "mps":
        backend = getattr(torch.backends, "mps", None)
        if backend is None or not backend.is_available():
            raise ConfigError(f"{what} {device!r}: MPS is not available on this machine (use cpu)")
        return device
    raise ConfigError(f"{what} {device!r}: wamlab runs on cpu, cuda, cuda:N (or mps), not {dev.type}")


def check_out_outside(out: str | os.PathLike, inputs: dict[str, str | os.PathLike], what: str = "--out") -> None:
    """Refuse an output folder that is one of ``inputs`` (name -> folder) or lies inside one."""
    o = Path(os.path.realpath(out))
    for name, folder in inputs.items():
        f = Path(os.path.realpath(folder))
        if o == f or f in o.parents:
            rel = "is" if o == f else "lies inside"
            raise ConfigError(f"{what} {out} {rel} {name} {folder}: the run would write into its input; "
                              f"choose an {what} outside it")


_PATH_ERRNOS = {
    errno.EEXIST: "exists and is not a folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.ENAMETOOLONG: "the name is too long for the file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "no space left on the device",
    errno.EISDIR: "is a folder, not a file",
    errno.ELOOP: "too many symbolic links",
}


def describe_os_error(exc: OSError, what: str = "") -> str:
    """``[<what> ]<path>: <reason>`` for an OSError about a path (the errno's text when it
    is not one of the path errors above); long paths are shortened."""
    reason = _PATH_ERRNOS.get(exc.errno) if exc.errno is not None else None
    reason = reason or exc.strerror or str(exc)
    if exc.filename is None:
        return f"{what + ': ' if what else ''}{reason}"
    where = str(exc.filename)
    if len(where) > 160:
        where = f"{where[:80]}...{where[-60:]} ({len(where)} characters)"
    return f"{what + ' ' if what else ''}{where}: {reason}"


@contextlib.contextmanager
def path_errors(what: str) -> Iterator[None]:
    """Turn an ``OSError`` about a path raised in the block into a one-line ConfigError
    ``<what> <path>: <reason>`` (errors wamlab already reports pass through unchanged)."""
    try:
        yield
    except WamlabError:
        raise
    except OSError as exc:
        if exc.errno not in _PATH_ERRNOS or exc.filename is None:
            raise
        raise ConfigError(describe_os_error(exc, what)) from exc
