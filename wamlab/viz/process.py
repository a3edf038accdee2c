"""Stopping a viewer server (meshcat, Rerun) that runs in its own process group."""

from __future__ import annotations

import os
import signal
import subprocess
import time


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


__all__ = ["stop_process_group"]
