"""Rerun logging of episodes and rollouts on a time line (DESIGN.md, "Live views").

:func:`log_episode` takes one episode as a mapping of feature name to per-frame arrays
(what ``wamlab.data`` readers return, or what a rollout collects) and logs, per frame
on the ``frame`` sequence timeline and the ``time`` timeline (seconds = frame / fps):

* ``observation.images.<cam>``  -> ``cameras/<cam>/rgb``   (``rr.Image``)
* ``observation.depth.<cam>``   -> ``cameras/<cam>/depth`` (``rr.DepthImage``, metres)
* ``observation.tracks`` [N,3] (+ ``observation.tracks_visible`` [N]) -> ``scene/tracks``
  (``rr.Points3D``, invisible points grey)
* ``observation.scene_flow`` [N,3] -> ``scene/flow`` (``rr.Arrows3D`` from the track
  origins at the window start)
* ``observation.motion`` [22] -> ``motion/<dim name>`` scalars and the decoded head,
  hands and feet as ``motion/keypoints`` (``rr.Points3D`` in the canonical frame)
* ``action`` [A] -> ``action/<i>`` scalars; ``gating`` [M] -> ``gating/expert_<i>``
* ``subtask_index`` / ``subtask`` -> ``events`` text log whenever the subtask changes

Sinks: :func:`open_recording` writes an ``.rrd`` file (``save=``) and/or streams to a
viewer served by the ``rerun`` CLI bound to 127.0.0.1 (:func:`serve_viewer`). Rerun's
Python ``serve_web_viewer`` listens on every interface, so it is never used here.

Viewer faults: a recording streaming to a live viewer can be wrapped in
:class:`GuardedRecording` (``open_recording(..., guard=True)``): when the viewer dies or
cannot be reached (Rerun raises from ``flush``), one ``ViewerWarning`` is issued and the
recording becomes a no-op, so the rollout that logs to it continues. Keep ``.rrd`` files
in a recording of their own (unguarded): a failure to write the user's file is an error.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wamlab import keys
from wamlab.errors import ConfigError, ViewerError

TRACKS = keys.OBS_TRACKS
TRACKS_VISIBLE = keys.OBS_TRACKS_VISIBLE
SCENE_FLOW = "observation.scene_flow"  # derived for logging (a dataset stores tracks only)
DEPTH_PREFIX = keys.OBS_DEPTH + "."
GATING = "gating"
SUBTASK = keys.SUBTASK


class ViewerWarning(RuntimeWarning):
    """A live viewer failed; the work it was watching goes on without it."""


class GuardedRecording:
    """A Rerun recording whose failures (viewer dead or unreachable) warn once, then no-op.

    Every method of the wrapped ``rr.RecordingStream`` is forwarded; the first exception
    one raises issues a ``ViewerWarning`` and makes every later call return None.
    ``flush()`` waits at most ``flush_timeout_s`` (Rerun's default is unbounded).
    ``alive`` says whether it still works; ``error`` holds the first failure.
    """

    def __init__(self, rec: Any, what: str = "rerun", *, flush_timeout_s: float = 10.0) -> None:
        self._rec, self._what = rec, what
        self.flush_timeout_s = float(flush_timeout_s)
        self.error: BaseException | None = None

    @property
    def alive(self) -> bool:
        return self.error is None

    def fail(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc
            warnings.warn(f"{self._what} viewer failed ({type(exc).__name__}: {exc}); continuing "
                          "without it", ViewerWarning, stacklevel=3)

    def flush(self, *, timeout_sec: float | None = None) -> None:
        self._call("flush", timeout_sec=self.flush_timeout_s if timeout_sec is None else timeout_sec)

    def _call(self, name: str, *args, **kwargs):
        if self.error is not None:
            return None
        try:
            return getattr(self._rec, name)(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - gRPC errors surface as RuntimeError
            self.fail(exc)
            return None

    def __getattr__(self, name: str):
        if name.startswith("_"):  # not set yet (copy / pickle): no recursion through _rec
            raise AttributeError(name)
        attr = getattr(self._rec, name)
        if not callable(attr):
            return attr
        return lambda *a, **k: self._call(name, *a, **k)


def open_recording(app_id: str = "wamlab", *, save: str | Path | None = None, connect: str | None = None,
                   guard: bool = False):
    """A new ``rr.RecordingStream`` writing to ``save`` (.rrd) and/or a gRPC viewer URL.

    ``guard=True`` wraps it in :class:`GuardedRecording` (for a live viewer only: the
    ``.rrd`` file of a guarded recording would silently stop too, so both together raise).
    """
    import rerun as rr

    if guard and save is not None:
        raise ConfigError("open_recording: a guarded recording is for a live viewer; write the "
                          ".rrd file with a recording of its own")
    rec = rr.RecordingStream(app_id)
    if save is not None:
        path = Path(save)
        if path.suffix != ".rrd":
            raise ConfigError(f"save={str(path)!r}: Rerun recordings end in .rrd")
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path))
    if guard:
        rec = GuardedRecording(rec)  # a failure to connect warns too
    if connect is not None:
        rec.connect_grpc(connect)
    return rec


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class _ViewerMissing(ViewerError, FileNotFoundError):
    """The ``rerun`` executable is not installed."""


def _rerun_executable() -> str:
    """The viewer binary of the ``rerun-cli`` package (so no Python wrapper stands between the
    supervisor and the server), else the ``rerun`` command beside this interpreter or on PATH."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        binary = Path(folder) / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    beside = Path(sys.executable).parent / "rerun"  # the venv's own, even when not on PATH
    exe = str(beside) if beside.exists() else shutil.which("rerun")
    if exe is None:
        raise _ViewerMissing("the `rerun` command (from rerun-sdk) is not on PATH")
    return exe


def serve_viewer(*, bind: str = "127.0.0.1", grpc_port: int | None = None, web_port: int | None = None,
                 wait_s: float = 20.0) -> tuple[subprocess.Popen, str, str]:
    """Start ``rerun --serve-web --bind BIND`` and return ``(process, grpc_url, web_url)``.

    Loopback by default; pass another ``bind`` explicitly to expose it. The viewer stops
    with :func:`stop_viewer`, and by itself within a second when this process dies
    (:mod:`wamlab.viz.process`).
    """
    if not isinstance(bind, str) or not bind or any(c.isspace() for c in bind):
        raise ConfigError(f"serve_viewer: bind must be an address such as '127.0.0.1', got {bind!r}")
    from wamlab.viz.process import popen_kwargs, supervised

    exe = _rerun_executable()
    grpc_port = grpc_port or _free_port(bind)
    web_port = web_port or _free_port(bind)
    # its own process group (stop_viewer ends everything in it), under a supervisor that
    # stops it when this process dies, even by kill -9
    proc = subprocess.Popen(
        supervised([exe, "--serve-web", "--bind", bind, "--port", str(grpc_port),
                    "--web-viewer-port", str(web_port)]),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, **popen_kwargs(),
    )
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ViewerError(f"rerun viewer exited with code {proc.returncode}")
        try:
            with socket.create_connection((bind, grpc_port), timeout=0.5):
                break
        except OSError:
            time.sleep(0.2)
    else:
        stop_viewer(proc)
        raise ViewerError(f"rerun viewer did not open port {grpc_port} on {bind} within {wait_s} s")
    return proc, f"rerun+http://{bind}:{grpc_port}/proxy", f"http://{bind}:{web_port}"


def _frame_count(episode: Mapping[str, Any]) -> int:
    lengths = {k: len(v) for k, v in episode.items() if hasattr(v, "__len__") and not isinstance(v, str)}
    if not lengths:
        raise ConfigError("log_episode: the episode has no per-frame features")
    n = max(lengths.values())
    short = {k: m for k, m in lengths.items() if m != n}
    if short:
        raise ConfigError(f"log_episode: features have different lengths (expected {n}): {short}")
    return n


def stop_viewer(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """Stop a viewer started by :func:`serve_viewer`, with every process of its group.

    The ``rerun`` entry point is a Python wrapper that runs the real viewer binary as a
    child; terminating the wrapper alone would leave the binary listening.
    """
    from wamlab.viz.process import stop_process_group

    stop_process_group(proc, timeout_s)


def log_episode(rec, episode: Mapping[str, Any], *, fps: float, prefix: str = "") -> int:
    """Log one episode frame by frame into ``rec``; returns the number of frames logged."""
    import rerun as rr

    from wamlab.sim.motion import MotionSpec, decode_motion

    if fps <= 0:
        raise ConfigError(f"fps must be positive, got {fps}")
    n = _frame_count(episode)
    root = f"{prefix.rstrip('/')}/" if prefix else ""
    image_keys = sorted(k for k in episode if k.startswith(keys.OBS_IMAGES + "."))
    depth_keys = sorted(k for k in episode if k.startswith(DEPTH_PREFIX))
    motion = np.asarray(episode[keys.OBS_MOTION], dtype=np.float64) if keys.OBS_MOTION in episode else None
    decoded = decode_motion(motion) if motion is not None else None
    subtask_index = episode.get(keys.SUBTASK_INDEX)
    subtask_label = episode.get(SUBTASK)
    last_subtask = None
    for t in range(n):
        if not getattr(rec, "alive", True):  # a guarded live viewer failed: nothing to send to
            break
        rec.set_time("frame", sequence=t)
        rec.set_time("time", duration=t / fps)
        for k in image_keys:
            cam = k[len(keys.OBS_IMAGES) + 1:]
            rec.log(f"{root}cameras/{cam}/rgb", rr.Image(np.asarray(episode[k][t])))
        for k in depth_keys:
            cam = k[len(DEPTH_PREFIX):]
            rec.log(f"{root}cameras/{cam}/depth", rr.DepthImage(np.asarray(episode[k][t]), meter=1.0))
        if TRACKS in episode:
            pts = np.asarray(episode[TRACKS][t], dtype=np.float32)
            vis = np.asarray(episode[TRACKS_VISIBLE][t], bool) if TRACKS_VISIBLE in episode else np.ones(len(pts), bool)
            colors = np.where(vis[:, None], [[255, 80, 0]], [[128, 128, 128]]).astype(np.uint8)
            rec.log(f"{root}scene/tracks", rr.Points3D(pts, colors=colors, radii=0.004))
            if SCENE_FLOW in episode:
                flow = np.asarray(episode[SCENE_FLOW][t], dtype=np.float32)
                rec.log(f"{root}scene/flow", rr.Arrows3D(origins=pts - flow, vectors=flow))
        if motion is not None:
            for i, name in enumerate(MotionSpec.NAMES):
                rec.log(f"{root}motion/{name}", rr.Scalars(float(motion[t, i])))
            kp = np.concatenate([decoded.head_pos[t][None], decoded.hands[t], decoded.feet[t]], axis=0)
            rec.log(f"{root}motion/keypoints", rr.Points3D(kp, labels=["head", "left_hand", "right_hand",
                                                                      "left_foot", "right_foot"], radii=0.02))
        if keys.ACTION in episode:
            for i, v in enumerate(np.asarray(episode[keys.ACTION][t], dtype=np.float64).ravel()):
                rec.log(f"{root}action/{i}", rr.Scalars(float(v)))
        if GATING in episode:
            for i, v in enumerate(np.asarray(episode[GATING][t], dtype=np.float64).ravel()):
                rec.log(f"{root}gating/expert_{i}", rr.Scalars(float(v)))
        if subtask_index is not None or subtask_label is not None:
            current = (int(subtask_index[t]) if subtask_index is not None else None,
                       str(subtask_label[t]) if subtask_label is not None else None)
            if current != last_subtask:
                rec.log(f"{root}events", rr.TextLog(f"subtask {current[0]}: {current[1] or ''}".strip()))
                last_subtask = current
    return n
