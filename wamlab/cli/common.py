"""Shared pieces of the ``wamlab`` subcommands: argument checks (with the "did you mean"
suggestions of :mod:`wamlab.suggest`, importable from here too), the output lock taken before
the heavy imports, and ``--randomize`` parsing."""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from wamlab.errors import ConfigError, WamlabError
from wamlab.suggest import nearest_names, summarise_choices

__all__ = ["check_policy_name", "check_task_name", "nearest_names", "summarise_choices"]


def check_task_name(name: str) -> None:
    """A ConfigError with the nearest task names when ``name`` is not a registered task."""
    from wamlab.sim.tasks import TASKS, task_names  # lazy: mujoco is not needed for `wamlab --help`

    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; "
                          + summarise_choices(name, task_names(), "tasks", "`wamlab list tasks`"))


def check_policy_name(name: str) -> None:
    """A ConfigError with the nearest policy names when ``name`` is not a known policy."""
    # lazy: torch is not needed for `wamlab --help`
    from wamlab.policy import policy_class, policy_names

    try:
        policy_class(name)
    except ConfigError:
        raise ConfigError(f"unknown policy {name!r}; "
                          + summarise_choices(name, policy_names(), "policies", "`wamlab list policies`")
                          ) from None



def _as_wamlab_error(fn: Callable[..., int], *a, **kw) -> int:
    """Run ``fn``; its builtin ValueError / FileNotFoundError (bad arguments, in modules that
    predate ``wamlab.errors``) become a :class:`~wamlab.errors.ConfigError`."""
    try:
        return fn(*a, **kw)
    except WamlabError:
        raise
    except (ValueError, FileNotFoundError) as exc:
        raise ConfigError(str(exc)) from exc



def _at_least(args: argparse.Namespace, minimum: int, *names: str) -> None:
    """A ConfigError naming the first of ``names`` (argparse dests) set below ``minimum``."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value < minimum:
            raise ConfigError(f"--{name.replace('_', '-')} {value}: must be >= {minimum}")



def _output_lock(out, what: str):
    """The output's :class:`~wamlab.lock.OutputLock`, taken before the heavy imports so that a
    second run on the same folder is refused at once (the library takes it again, re-entrant);
    nothing when ``out`` is a file (the command reports that itself)."""
    # lazy: keeps `import wamlab.cli` light (json, shlex, fcntl, threading)
    from wamlab.lock import OutputLock

    if out is None or (Path(out).exists() and not Path(out).is_dir()) or os.environ.get("RANK", "0") != "0":
        return contextlib.nullcontext()
    return OutputLock(out, what=what)



def _randomize(values: Sequence[str] | None) -> str | None:
    """The ``--randomize`` occurrences as one comma-separated list (each may itself be a
    comma-separated list): None when the flag was not given, ``"none"`` when every
    occurrence is ``none`` (or empty); ``none`` next to an axis is an error."""
    if values is None:
        return None
    axes, none = [], False
    for value in values:
        parts = [a.strip() for a in value.split(",") if a.strip()]
        if not parts or [a.lower() for a in parts] == ["none"]:
            none = True
        elif any(a.lower() == "none" for a in parts):
            raise ConfigError(f"--randomize {value!r}: 'none' cannot be combined with axes")
        else:
            axes += parts
    if none and axes:
        raise ConfigError(f"--randomize: 'none' cannot be combined with axes {axes}")
    return ",".join(dict.fromkeys(axes)) if axes else "none"
