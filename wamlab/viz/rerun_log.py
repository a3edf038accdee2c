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
* ``observation.motion`` [22] -> ``motion`` (one multi-series ``rr.Scalars`` entity, the
  series named by ``MotionSpec.NAMES``) and the decoded head, hands and feet as
  ``motion/keypoints`` (``rr.Points3D`` in the canonical frame)
* ``action`` [A] -> ``action``, ``observation.state`` [D] -> ``state``, ``gating`` [M] ->
  ``gating``: one multi-series scalar entity each, series named by ``names=`` (else
  ``<signal>_<i>``), the names logged once as static ``rr.SeriesLines``
* ``subtask_index`` / ``subtask`` -> ``events`` text log whenever the subtask changes, and a
  ``subtask`` scalar (the index, a step plot on the time series) marking the boundaries

The 3D scene (``scene=`` a :class:`SceneLayout` of the MuJoCo model, and per frame
``scene.body_poses`` [B, 7] from :meth:`SceneLayout.capture`): every body with visible
geoms is an entity ``scene/bodies/<body>`` whose ``rr.Transform3D`` (world pose) is logged
per frame (static bodies once); its geoms are logged once as static children
``scene/bodies/<body>/<geom>`` (``rr.Boxes3D`` / ``rr.Ellipsoids3D`` / ``rr.Capsules3D`` /
``rr.Cylinders3D`` / ``rr.Mesh3D``, coloured as in MuJoCo). Each camera is a frustum
``scene/cameras/<cam>`` (``rr.Pinhole`` + ``rr.Transform3D`` per frame from
``scene.camera_pose.<cam>`` [4, 4], OpenCV axes) holding its image. :func:`blueprint` lays
out the 3D view, the cameras, the time series and the events; :func:`log_episode` sends it.
:class:`RolloutStreams` collects all of this from a ``WamEnv`` rollout.

Sinks: :func:`open_recording` writes an ``.rrd`` file (``save=``) and/or streams to a
viewer served by the ``rerun`` CLI bound to 127.0.0.1 (:func:`serve_viewer`). Rerun's
Python ``serve_web_viewer`` listens on every interface, so it is never used here.
:func:`close_live` ends a live session without Rerun's transport ``ERROR`` lines (flush and
disconnect first, then stop the viewer).

Viewer faults: a recording streaming to a live viewer can be wrapped in
:class:`GuardedRecording` (``open_recording(..., guard=True)``): when the viewer dies or
cannot be reached (Rerun raises from ``flush``), one ``ViewerWarning`` is issued and the
recording becomes a no-op, so the rollout that logs to it continues. Keep ``.rrd`` files
in a recording of their own (unguarded): a failure to write the user's file is an error.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from wamlab import keys
from wamlab.errors import ConfigError, ViewerError
from wamlab.sim.env import lerobot_observation
from wamlab.sim.motion import MotionSpec, decode_motion
from wamlab.viz.process import popen_kwargs, stop_process_group, supervised

TRACKS = keys.OBS_TRACKS
TRACKS_VISIBLE = keys.OBS_TRACKS_VISIBLE
SCENE_FLOW = "observation.scene_flow"  # derived for logging (a dataset stores tracks only)
DEPTH_PREFIX = keys.OBS_DEPTH + "."
GATING = "gating"
SUBTASK = keys.SUBTASK
BODY_POSES = "scene.body_poses"  # per frame [B, 7]: position, quaternion (w, x, y, z)
CAMERA_POSE_PREFIX = "scene.camera_pose."  # + "<camera>": per frame T_world_cam [4, 4]
SCENE = "scene"
SCALAR_SIGNALS = {keys.ACTION: "action", keys.OBS_STATE: "state", GATING: "gating"}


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
    import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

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
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise ViewerError(f"rerun viewer exited with code {proc.returncode}")
            try:
                with socket.create_connection((bind, grpc_port), timeout=0.5):
                    break
            except OSError:
                time.sleep(0.2)
        else:
            raise ViewerError(f"rerun viewer did not open port {grpc_port} on {bind} within {wait_s} s")
    except BaseException:  # also Ctrl-C while it starts: no viewer is left behind
        stop_viewer(proc)
        raise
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
    stop_process_group(proc, timeout_s)


def close_live(rec, proc: subprocess.Popen | None, *, flush_timeout_s: float = 10.0) -> None:
    """End a live session: flush ``rec`` into the viewer ``proc`` while it still runs, close the
    recording's sinks (an ``.rrd`` file among them gets its footer), then :func:`stop_viewer`.

    In that order Rerun prints nothing. Stopped the other way round, the recording's gRPC
    client writes into a closed socket and Rerun logs ``ERROR ... transport error`` lines, then
    ``Failed to flush ...`` when the recording is dropped at exit. A viewer that has already
    exited is not flushed to: what Rerun then reports is a real fault. The viewer is stopped
    even when flushing fails (a flush that takes over ``flush_timeout_s`` raises).

    ``disconnect()`` waits, with no limit of its own, until the viewer has taken what was sent
    (``flush()`` returns once the data is queued). A viewer that no longer answers (hung,
    stopped, starved of CPU) would keep a Ctrl-C waiting for ever, so the disconnect runs in a
    thread given ``flush_timeout_s``; past that the viewer is stopped, which ends the wait
    (Rerun then reports the transport error: the viewer did fail).
    """
    closing: threading.Thread | None = None
    failure: list[BaseException] = []

    def disconnect() -> None:
        try:
            rec.disconnect()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            failure.append(exc)

    try:
        if rec is not None:
            if proc is None or proc.poll() is None:
                rec.flush(timeout_sec=flush_timeout_s)
            closing = threading.Thread(target=disconnect, name="rerun-disconnect", daemon=True)
            closing.start()
            closing.join(flush_timeout_s)  # a viewer that answers takes well under a second
    finally:
        if proc is not None:
            stop_viewer(proc)
        if closing is not None:
            closing.join(flush_timeout_s)  # the viewer gone, the disconnect returns
    if failure:
        raise failure[0]


def _safe(name: str) -> str:
    return name.replace("/", "_").replace(" ", "_") or "_"


class SceneLayout:
    """What of a MuJoCo model a Rerun recording draws: bodies with visible geoms, their
    shapes, and the cameras (intrinsics, image sizes).

    ``SceneLayout.from_world(world)`` takes the world's model and renderer cameras;
    :meth:`capture` reads one frame's poses from ``MjData``; :meth:`log_static` logs the
    shapes (once, static); :meth:`log_frame` logs one frame's transforms.
    """

    def __init__(self, model, *, cameras: Mapping[str, tuple[np.ndarray, tuple[int, int]]] | None = None,
                 max_group: int = 2, camera_poses=None) -> None:
        self.model = model
        self.max_group = int(max_group)
        self.cameras = dict(cameras or {})  # name -> (K [3, 3], (height, width))
        self._camera_poses = camera_poses  # callable(data, cam) -> T_world_cam
        geoms: dict[int, list[int]] = {}
        for g in range(model.ngeom):
            if model.geom_group[g] > self.max_group:
                continue
            rgba = model.mat_rgba[model.geom_matid[g]] if model.geom_matid[g] >= 0 else model.geom_rgba[g]
            if rgba[3] <= 0.0 or int(model.geom_type[g]) == mujoco.mjtGeom.mjGEOM_HFIELD:
                continue
            geoms.setdefault(int(model.geom_bodyid[g]), []).append(g)
        self.bodies = sorted(geoms)
        self.geoms = geoms
        self.body_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
                           for b in self.bodies]
        self.moving = np.array([model.body_weldid[b] != 0 or model.body_mocapid[b] >= 0
                                for b in self.bodies], bool)

    @classmethod
    def from_world(cls, world, **kwargs) -> SceneLayout:
        r = world.renderer
        cams = {c: (np.asarray(r.intrinsics(c), np.float64), tuple(r.size(c))) for c in r.cameras}
        return cls(world.model, cameras=cams, camera_poses=r.camera_pose, **kwargs)

    def body_path(self, i: int, root: str = "") -> str:
        return f"{root}{SCENE}/bodies/{_safe(self.body_names[i])}"

    def capture(self, data) -> dict[str, np.ndarray]:
        """One frame: ``scene.body_poses`` [B, 7] and ``scene.camera_pose.<cam>`` [4, 4]."""
        idx = np.asarray(self.bodies, int)
        out = {BODY_POSES: np.concatenate([data.xpos[idx], data.xquat[idx]], axis=1).astype(np.float32)}
        if self._camera_poses is not None:
            for cam in self.cameras:
                out[CAMERA_POSE_PREFIX + cam] = np.asarray(self._camera_poses(data, cam), np.float32)
        return out

    def _shape(self, g: int):
        import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

        m = self.model
        gtype, size = int(m.geom_type[g]), np.asarray(m.geom_size[g], np.float32)
        rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
        color = (np.clip(np.asarray(rgba), 0, 1) * 255).astype(np.uint8)[None]
        if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
            return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=color, fill_mode="solid")
        if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            return rr.Ellipsoids3D(half_sizes=[size[:3]], colors=color, fill_mode="solid")
        if gtype == mujoco.mjtGeom.mjGEOM_BOX:
            return rr.Boxes3D(half_sizes=[size[:3]], colors=color, fill_mode="solid")
        if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:  # Rerun's runs from its origin along +z
            return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]],
                                 colors=color)
        if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
            return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=color, fill_mode="solid")
        if gtype == mujoco.mjtGeom.mjGEOM_PLANE:
            sx, sy = float(size[0]) or 5.0, float(size[1]) or 5.0
            return rr.Boxes3D(half_sizes=[[sx, sy, 0.0005]], centers=[[0, 0, -0.0005]], colors=color,
                              fill_mode="solid")
        if gtype == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = int(m.geom_dataid[g])
            va, vn = m.mesh_vertadr[mesh], m.mesh_vertnum[mesh]
            fa, fn = m.mesh_faceadr[mesh], m.mesh_facenum[mesh]
            return rr.Mesh3D(vertex_positions=np.asarray(m.mesh_vert[va:va + vn], np.float32),
                             triangle_indices=np.asarray(m.mesh_face[fa:fa + fn], np.uint32),
                             albedo_factor=color[0])
        return None

    def log_static(self, rec, root: str = "") -> None:
        """The geoms (static children of their bodies, placed in the body frame) and the
        cameras' frusta; the poses of bodies that never move."""
        import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

        m = self.model
        for i, b in enumerate(self.bodies):
            path = self.body_path(i, root)
            for g in self.geoms[b]:
                shape = self._shape(g)
                if shape is None:
                    continue
                gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
                q = np.asarray(m.geom_quat[g], np.float64)
                rec.log(f"{path}/{_safe(gname)}", rr.Transform3D(
                    translation=np.asarray(m.geom_pos[g], np.float64),
                    quaternion=rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]])), static=True)
                rec.log(f"{path}/{_safe(gname)}", shape, static=True)
        for cam, (K, (h, w)) in self.cameras.items():
            rec.log(f"{root}{SCENE}/cameras/{cam}", rr.Pinhole(image_from_camera=K, resolution=[w, h],
                                                              camera_xyz=rr.ViewCoordinates.RDF,
                                                              image_plane_distance=0.15), static=True)

    def log_frame(self, rec, frame: Mapping[str, Any], root: str = "", first: bool = False) -> None:
        """One frame's body transforms (moving bodies; all of them when ``first``) and camera poses."""
        import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

        poses = frame.get(BODY_POSES)
        if poses is not None:
            poses = np.asarray(poses, np.float64)
            for i in range(len(self.bodies)):
                if not (first or self.moving[i]):
                    continue
                p = poses[i]
                rec.log(self.body_path(i, root), rr.Transform3D(
                    translation=p[:3], quaternion=rr.Quaternion(xyzw=[p[4], p[5], p[6], p[3]])),
                    static=not self.moving[i])
        for cam in self.cameras:
            T = frame.get(CAMERA_POSE_PREFIX + cam)
            if T is not None:
                T = np.asarray(T, np.float64)
                rec.log(f"{root}{SCENE}/cameras/{cam}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))


def blueprint(prefix: str = "", cameras: Sequence[str] = (), signals: Sequence[str] = ("action", "state", "motion"),
              *, cameras_in_scene: bool = False):
    """A Rerun blueprint: the 3D scene with the cameras in a row below it (left), the time
    series of ``signals`` and the events log (right). ``cameras_in_scene``: the camera
    images live in their frusta (``scene/cameras/<cam>``), else under ``cameras/<cam>``."""
    import rerun.blueprint as rrb  # lazy: rerun-sdk only when logging to Rerun

    root = f"/{prefix.strip('/')}" if prefix else ""
    view_3d = rrb.Spatial3DView(origin=f"{root}/{SCENE}", name="3D scene",
                                contents=["$origin/**", f"{root}/motion/keypoints"])
    cam_root = f"{root}/{SCENE}/cameras" if cameras_in_scene else f"{root}/cameras"
    cams = [rrb.Spatial2DView(origin=f"{cam_root}/{c}", name=c) for c in cameras]
    series = [rrb.TimeSeriesView(origin=f"{root}/{s}", contents="$origin", name=s) for s in signals]
    right = rrb.Vertical(*series, rrb.TextLogView(origin=f"{root}/events", name="events"))
    left = rrb.Vertical(view_3d, rrb.Horizontal(*cams), row_shares=[3, 1]) if cams else view_3d
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=True)


def _scalar_names(signal: str, width: int, names: Sequence[str] | None) -> list[str]:
    if names is not None and len(names) == width:
        return [str(n) for n in names]
    return [f"{signal}_{i}" for i in range(width)]


def log_episode(rec, episode: Mapping[str, Any], *, fps: float, prefix: str = "",
                scene: SceneLayout | None = None, names: Mapping[str, Sequence[str]] | None = None,
                send_blueprint: bool = True) -> int:
    """Log one episode frame by frame into ``rec``; returns the number of frames logged.

    ``scene``: the :class:`SceneLayout` whose bodies and cameras ``scene.*`` features
    describe (the 3D view); ``names``: per-series names of ``action`` /
    ``observation.state`` / ``gating`` (dataset feature names); ``send_blueprint``: send
    :func:`blueprint` for this episode's entities (make it the viewer's layout).
    """
    import rerun as rr  # lazy: rerun-sdk only when logging to Rerun

    if fps <= 0:
        raise ConfigError(f"fps must be positive, got {fps}")
    n = _frame_count(episode)
    names = dict(names or {})
    root = f"{prefix.rstrip('/')}/" if prefix else ""
    image_keys = sorted(k for k in episode if k.startswith(keys.OBS_IMAGES + "."))
    depth_keys = sorted(k for k in episode if k.startswith(DEPTH_PREFIX))
    motion = np.asarray(episode[keys.OBS_MOTION], dtype=np.float64) if keys.OBS_MOTION in episode else None
    decoded = decode_motion(motion) if motion is not None else None
    subtask_index = episode.get(keys.SUBTASK_INDEX)
    subtask_label = episode.get(SUBTASK)
    signals = {k: np.asarray(episode[k], dtype=np.float64).reshape(n, -1)
               for k in SCALAR_SIGNALS if k in episode}
    scene_cams = set(scene.cameras) if scene is not None else set()

    cams_in_scene = bool(image_keys) and all(k[len(keys.OBS_IMAGES) + 1:] in scene_cams for k in image_keys)

    def image_path(cam: str, kind: str) -> str:  # images inside their frustum when the scene has it
        return f"{root}{SCENE}/cameras/{cam}" if cams_in_scene else f"{root}cameras/{cam}/{kind}"

    # static: series names and styles, the scene's shapes, the layout
    if motion is not None:
        rec.log(f"{root}motion", rr.SeriesLines(names=list(MotionSpec.NAMES)), static=True)
    for k, values in signals.items():
        signal = SCALAR_SIGNALS[k]
        rec.log(f"{root}{signal}", rr.SeriesLines(names=_scalar_names(signal, values.shape[1], names.get(k))),
                static=True)
    if subtask_index is not None:
        rec.log(f"{root}subtask", rr.SeriesLines(names=["subtask index"]), static=True)
    if scene is not None:
        scene.log_static(rec, root)
    if send_blueprint and hasattr(rec, "send_blueprint"):
        cams = [k[len(keys.OBS_IMAGES) + 1:] for k in image_keys]
        shown = [SCALAR_SIGNALS[k] for k in signals] + (["motion"] if motion is not None else [])
        in_scene = bool(cams) and all(c in scene_cams for c in cams)
        rec.send_blueprint(blueprint(prefix, cams, shown, cameras_in_scene=in_scene))
    last_subtask = None
    for t in range(n):
        if not getattr(rec, "alive", True):  # a guarded live viewer failed: nothing to send to
            break
        rec.set_time("frame", sequence=t)
        rec.set_time("time", duration=t / fps)
        if scene is not None:
            scene.log_frame(rec, {k: v[t] for k, v in episode.items()
                                  if k == BODY_POSES or k.startswith(CAMERA_POSE_PREFIX)}, root, first=t == 0)
        for k in image_keys:
            cam = k[len(keys.OBS_IMAGES) + 1:]
            rec.log(image_path(cam, "rgb"), rr.Image(np.asarray(episode[k][t])))
        for k in depth_keys:
            cam = k[len(DEPTH_PREFIX):]
            rec.log(f"{root}cameras/{cam}/depth", rr.DepthImage(np.asarray(episode[k][t]), meter=1.0))
        if TRACKS in episode:
            pts = np.asarray(episode[TRACKS][t], dtype=np.float32)
            vis = np.asarray(episode[TRACKS_VISIBLE][t], bool) if TRACKS_VISIBLE in episode else np.ones(len(pts), bool)
            colors = np.where(vis[:, None], [[255, 80, 0]], [[128, 128, 128]]).astype(np.uint8)
            rec.log(f"{root}{SCENE}/tracks", rr.Points3D(pts, colors=colors, radii=0.004))
            if SCENE_FLOW in episode:
                flow = np.asarray(episode[SCENE_FLOW][t], dtype=np.float32)
                rec.log(f"{root}{SCENE}/flow", rr.Arrows3D(origins=pts - flow, vectors=flow))
        if motion is not None:
            rec.log(f"{root}motion", rr.Scalars(motion[t]))
            kp = np.concatenate([decoded.head_pos[t][None], decoded.hands[t], decoded.feet[t]], axis=0)
            rec.log(f"{root}motion/keypoints", rr.Points3D(kp, labels=["head", "left_hand", "right_hand",
                                                                      "left_foot", "right_foot"], radii=0.02))
        for k, values in signals.items():
            rec.log(f"{root}{SCALAR_SIGNALS[k]}", rr.Scalars(values[t]))
        if subtask_index is not None or subtask_label is not None:
            current = (int(subtask_index[t]) if subtask_index is not None else None,
                       str(subtask_label[t]) if subtask_label is not None else None)
            if subtask_index is not None:
                rec.log(f"{root}subtask", rr.Scalars(float(current[0])))
            if current != last_subtask:
                text = f"subtask {current[0]}: {current[1] or ''}".strip()
                if last_subtask is not None:
                    text = f"subtask boundary -> {text}"
                rec.log(f"{root}events", rr.TextLog(text, level="INFO"))
                last_subtask = current
    return n


def action_names(world) -> list[str]:
    """Per-dimension names of a robot world's action (``G1Robot.action_layout``)."""
    emb = world.embodiment
    if not hasattr(emb, "action_layout"):
        return []
    layout = emb.action_layout(world.config.action_mode)
    special = {"hands": ["hand_left", "hand_right"], "locomotion": ["vx", "vy", "yaw_rate"]}
    out: list[str] = []
    for group, sl in sorted(layout.items(), key=lambda kv: kv[1].start):
        width = sl.stop - sl.start
        given = special.get(group)
        out += given if given is not None and len(given) == width else [f"{group}_{i}" for i in range(width)]
    return out


def state_names(world) -> list[str]:
    """Per-dimension names of a robot world's ``observation.state`` (proprioception keys)."""
    emb = world.embodiment
    if not hasattr(emb, "proprioception"):
        return []
    p = emb.proprioception(world.model, world.data)
    return [f"{k}_{i}" for k in emb.PROPRIO_KEYS for i in range(len(p[k]))]


class RolloutStreams:
    """Collects a ``WamEnv`` rollout (either observation layout) as :func:`log_episode` input,
    with the 3D scene: ``frame(env, obs)`` after reset and every step, ``action(a)`` per
    step, then ``log(rec, fps=..., prefix=...)``."""

    def __init__(self, env) -> None:
        world = env.unwrapped.world
        self.world = world
        self.scene = SceneLayout.from_world(world)
        self.names = {keys.ACTION: action_names(world), keys.OBS_STATE: state_names(world)}
        self.frames: dict[str, list] = {}

    def frame(self, env, obs: Mapping[str, Any]) -> None:
        flat = obs if keys.OBS_MOTION in obs else lerobot_observation(obs)
        w = env.unwrapped.world
        put = self.frames.setdefault
        for k, v in flat.items():
            if k.startswith(keys.OBS_IMAGES + ".") or k in (keys.OBS_STATE, keys.OBS_MOTION):
                put(k, []).append(np.asarray(v))
        k = min(int(w.subtask_index()), len(w.subtasks) - 1)
        put(keys.SUBTASK_INDEX, []).append(k)
        put(SUBTASK, []).append(w.subtask_instructions[k])
        for name, value in self.scene.capture(w.data).items():
            put(name, []).append(value)

    def action(self, action) -> None:
        self.frames.setdefault(keys.ACTION, []).append(np.asarray(action, np.float32))

    def episode(self) -> dict[str, np.ndarray]:
        """The frames as arrays; actions (one fewer than frames) padded with the last one."""
        out = {k: np.stack(v) if k != SUBTASK else np.asarray(v) for k, v in self.frames.items()}
        n = len(out.get(keys.OBS_MOTION, out.get(BODY_POSES, [])))
        if keys.ACTION in out and 0 < len(out[keys.ACTION]) < n:
            pad = np.repeat(out[keys.ACTION][-1:], n - len(out[keys.ACTION]), axis=0)
            out[keys.ACTION] = np.concatenate([out[keys.ACTION], pad])
        return out

    def log(self, rec, *, fps: float, prefix: str = "", send_blueprint: bool = True) -> int:
        return log_episode(rec, self.episode(), fps=fps, prefix=prefix, scene=self.scene, names=self.names,
                           send_blueprint=send_blueprint)
