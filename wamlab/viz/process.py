"""Viewer servers (meshcat, Rerun) as child processes that never outlive their parent.

A viewer server runs in its own session and process group (so that stopping it stops the
real server behind any wrapper script) and is tied to the life of the process that
started it in two ways:

* :func:`die_with_parent` -- the ``preexec_fn`` of the server: Linux's
  ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, so the kernel sends it SIGTERM the moment the
  parent dies, even by ``kill -9``. (The signal follows the *thread* that started the
  child, so :func:`popen_kwargs` only uses it from the main thread.)
* a watchdog on the parent's PID: the server (``wamlab.viz.meshcat_view``, or for an
  external binary this module run as a supervisor, ``python -m wamlab.viz.process
  --parent PID -- CMD...``) polls its parent and exits, stopping what it runs, once the
  parent is gone (within :data:`WATCHDOG_PERIOD_S`).

:func:`stop_process_group` stops such a server and everything in its group.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

WATCHDOG_PERIOD_S = 0.5
_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux; a no-op
    elsewhere). Meant as a ``preexec_fn``: it runs in the child between fork and exec."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass


def popen_kwargs() -> dict[str, Any]:
    """``subprocess.Popen`` keyword arguments for a viewer server: its own session, and the
    parent-death signal when called from the main thread (the only thread that lives as long
    as the process)."""
    kw: dict[str, Any] = {"start_new_session": True}
    if sys.platform.startswith("linux") and threading.current_thread() is threading.main_thread():
        kw["preexec_fn"] = die_with_parent
    return kw


def watch_parent(parent_pid: int, on_orphaned, period_s: float = WATCHDOG_PERIOD_S) -> threading.Thread:
    """Start a daemon thread that calls ``on_orphaned()`` once ``parent_pid`` is no longer
    this process's parent (it died and the process was re-parented)."""

    def loop() -> None:
        while os.getppid() == parent_pid:
            time.sleep(period_s)
        on_orphaned()

    t = threading.Thread(target=loop, name="wamlab-parent-watchdog", daemon=True)
    t.start()
    return t


def supervised(cmd: Sequence[str]) -> list[str]:
    """``cmd`` run under this module's supervisor: it stops ``cmd`` (and exits) when the
    process calling this function dies."""
    return [sys.executable, "-m", "wamlab.viz.process", "--parent", str(os.getpid()), "--", *cmd]


def _supervise(parent_pid: int, cmd: Sequence[str]) -> int:
    """Run ``cmd`` as a child (dying with this supervisor) until it exits or ``parent_pid``
    stops being this process's parent; SIGTERM / SIGHUP stop ``cmd`` too."""
    if os.getppid() != parent_pid:  # the parent died before we got here
        return 0
    child = subprocess.Popen(list(cmd), preexec_fn=die_with_parent)
    stopping = threading.Event()

    def stop(*_: Any) -> None:
        stopping.set()

    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, stop)
    while child.poll() is None and not stopping.is_set() and os.getppid() == parent_pid:
        stopping.wait(WATCHDOG_PERIOD_S)
    if child.poll() is None:
        _signal_own_group(signal.SIGTERM)  # cmd and whatever it started (a wrapper's real binary)
        try:
            child.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            _signal_own_group(signal.SIGKILL)
    return 0 if stopping.is_set() or child.returncode is None else int(child.returncode) & 0xFF


def _signal_own_group(sig: int) -> None:
    """Send ``sig`` to every process of this supervisor's group but itself."""
    me, group = os.getpid(), os.getpgrp()
    for name in os.listdir("/proc") if os.path.isdir("/proc") else []:
        if not name.isdigit() or int(name) == me:
            continue
        try:
            if os.getpgid(int(name)) == group:
                os.kill(int(name), sig)
        except OSError:
            continue


def stop_process_group(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM the process group of ``proc`` (SIGKILL after ``timeout_s``), reap ``proc``,
    then wait up to ``timeout_s`` until no process of the group is left (SIGKILL what is).

    Viewer entry points are often wrappers that run the real server as a child (Rerun's
    ``rerun`` script, meshcat's server); stopping the wrapper alone would leave the child
    listening. ``proc`` must have been started with ``start_new_session=True``.
    """
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=timeout_s)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    try:  # still there after the grace period: kill what is left of the group
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


__all__ = ["WATCHDOG_PERIOD_S", "die_with_parent", "popen_kwargs", "stop_process_group", "supervised",
           "watch_parent"]


if __name__ == "__main__":  # the supervisor: python -m wamlab.viz.process --parent PID -- CMD...
    import argparse

    ap = argparse.ArgumentParser(description="run CMD until the process PID dies")
    ap.add_argument("--parent", type=int, required=True)
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    command = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    sys.exit(_supervise(a.parent, command))
