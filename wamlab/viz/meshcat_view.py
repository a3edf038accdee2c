"""Live view of a MuJoCo scene in meshcat (DESIGN.md, "Live views").

:class:`MeshcatView` mirrors every visible geom of a compiled ``mujoco.MjModel`` into
a meshcat scene once (primitives as meshcat primitives, meshes as triangle meshes,
grouped under one node per body), then streams body poses from an ``MjData`` at every
:meth:`update`. Bodies welded to the world are sent once. Extra overlays: scene-flow
arrows (:meth:`set_arrows`), point clouds (:meth:`set_points`) and target markers
(:meth:`set_marker`).

Loopback by default: meshcat 0.3's own server binds its ZeroMQ socket to 127.0.0.1 but
its web server (tornado's ``listen(port)``) to *every* interface, with no option to
change it. wamlab therefore never starts meshcat's server: :func:`start_server` runs it
through this module (``python -m wamlab.viz.meshcat_view --host H``), with both sockets
bound to ``host`` (default ``127.0.0.1``; pass another address explicitly to expose the
viewer), and :class:`MeshcatView` connects a ``meshcat.Visualizer`` to it. In a notebook,
``view.jupyter_cell()`` embeds the viewer.

Viewer faults: with a live server (``guard=None`` picks it automatically), every call to
meshcat goes through :class:`GuardedVisualizer`: the ZeroMQ socket gets a send/receive
timeout (``timeout_s``, default 2 s) instead of meshcat's unbounded wait, and the first
failure (server killed, port closed, timeout) issues one ``ViewerWarning`` and turns the
view into a no-op, so the rollout it watches continues.
"""

from __future__ import annotations

import atexit
import os
import select
import subprocess
import sys
import time
import warnings
from typing import Any

import mujoco
import numpy as np

from wamlab.errors import ConfigError, ViewerError
from wamlab.viz.process import popen_kwargs, stop_process_group, watch_parent

_LOOPBACK = ("127.0.0.1", "localhost", "::1")

_PLANE_HALF_EXTENT = 10.0  # metres shown for an infinite MuJoCo plane


def _rgba_to_hex(rgba: np.ndarray) -> int:
    r, g, b = (np.clip(rgba[:3], 0.0, 1.0) * 255).astype(int)
    return int(r) << 16 | int(g) << 8 | int(b)


def _pose(pos: np.ndarray, mat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(mat).reshape(3, 3)
    T[:3, 3] = pos
    return T


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


# meshcat cylinders are built along their local y axis; MuJoCo's along z.
_Y_TO_Z = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def geom_primitives(model: mujoco.MjModel, geom_id: int) -> list[tuple[str, Any, np.ndarray]]:
    """The meshcat geometries drawing one MuJoCo geom: ``[(suffix, geometry, T_geom_part)]``.

    A capsule is a cylinder plus two spheres; a plane a thin box; a mesh its triangles
    (vertices are already in the geom frame after MuJoCo's mesh recentring).
    """
    # lazy: meshcat only with a viewer (wamlab.sim.view imports this module)
    import meshcat.geometry as mg

    gtype = int(model.geom_type[geom_id])
    size = model.geom_size[geom_id]
    eye = np.eye(4)
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE:
        return [("", mg.Sphere(float(size[0])), eye)]
    if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return [("", mg.Ellipsoid(size[:3].astype(float).tolist()), eye)]
    if gtype == mujoco.mjtGeom.mjGEOM_BOX:
        return [("", mg.Box((2 * size[:3]).astype(float).tolist()), eye)]
    if gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return [("", mg.Cylinder(float(2 * size[1]), float(size[0])), _Y_TO_Z)]
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
        r, h = float(size[0]), float(size[1])
        top, bottom = np.eye(4), np.eye(4)
        top[2, 3], bottom[2, 3] = h, -h
        return [("body", mg.Cylinder(2 * h, r), _Y_TO_Z), ("top", mg.Sphere(r), top),
                ("bottom", mg.Sphere(r), bottom)]
    if gtype == mujoco.mjtGeom.mjGEOM_PLANE:
        sx = float(size[0]) or _PLANE_HALF_EXTENT
        sy = float(size[1]) or _PLANE_HALF_EXTENT
        below = np.eye(4)
        below[2, 3] = -0.0005
        return [("", mg.Box([2 * sx, 2 * sy, 0.001]), below)]
    if gtype == mujoco.mjtGeom.mjGEOM_MESH:
        mesh_id = int(model.geom_dataid[geom_id])
        va, vn = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
        fa, fn = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
        verts = np.asarray(model.mesh_vert[va : va + vn], dtype=np.float32)
        faces = np.asarray(model.mesh_face[fa : fa + fn], dtype=np.uint32)
        return [("", mg.TriangularMeshGeometry(verts, faces), eye)]
    return []  # heightfields, SDFs: not mirrored


class ViewerWarning(RuntimeWarning):
    """A live viewer failed; the work it was watching goes on without it."""


def _stop_process_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    stop_process_group(proc, timeout_s)
    if proc.stdout is not None:
        proc.stdout.close()


def start_server(host: str = "127.0.0.1", *, wait_s: float = 30.0) -> tuple[subprocess.Popen, str, str]:
    """Start a meshcat server bound to ``host`` only; returns ``(process, zmq_url, web_url)``.

    Both the ZeroMQ socket and the web server listen on ``host`` (meshcat's own server
    exposes the web page on every interface). The process runs in its own session; it is
    stopped at interpreter exit, or earlier with :meth:`MeshcatView.close`, and it exits by
    itself within a second when this process dies, even by ``kill -9``
    (:mod:`wamlab.viz.process`: parent-death signal and a watchdog on this PID).
    """
    if not isinstance(host, str) or not host or any(c.isspace() for c in host):
        raise ViewerError(f"meshcat host must be an address such as '127.0.0.1', got {host!r}")
    cmd = [sys.executable, "-u", "-m", "wamlab.viz.meshcat_view", "--host", host, "--parent", str(os.getpid())]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL, **popen_kwargs())
    urls: dict[str, str] = {}
    deadline = time.monotonic() + wait_s
    buf = b""
    try:
        while len(urls) < 2:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ViewerError(f"the meshcat server on {host} did not start within {wait_s} s")
            ready, _, _ = select.select([proc.stdout], [], [], min(left, 0.5))
            if not ready:
                if proc.poll() is not None:
                    raise ViewerError(f"the meshcat server on {host} exited with code {proc.returncode}")
                continue
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                raise ViewerError(f"the meshcat server on {host} exited with code {proc.wait()}")
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                key, _, value = line.decode("utf-8", "replace").strip().partition("=")
                if key in ("zmq_url", "web_url") and value:
                    urls[key] = value
    except BaseException:
        _stop_process_group(proc)
        raise
    atexit.register(_stop_process_group, proc)
    return proc, urls["zmq_url"], urls["web_url"]


def _connect(zmq_url: str, timeout_s: float):
    """A ``meshcat.Visualizer`` on an existing server, its socket with timeouts (no hang)."""
    # lazy: meshcat and zmq only with a viewer (wamlab.sim.view imports this module)
    import meshcat
    import zmq

    ms = max(1, int(timeout_s * 1000))
    window = meshcat.visualizer.ViewerWindow.__new__(meshcat.visualizer.ViewerWindow)
    window.server_proc = None
    window.zmq_url = zmq_url

    def connect_zmq():
        window.zmq_socket = window.context.socket(zmq.REQ)
        for opt, v in ((zmq.RCVTIMEO, ms), (zmq.SNDTIMEO, ms), (zmq.LINGER, 0)):
            window.zmq_socket.setsockopt(opt, v)
        window.zmq_socket.connect(zmq_url)

    window.connect_zmq = connect_zmq
    connect_zmq()
    try:
        window.web_url = window.request_web_url()
    except zmq.ZMQError as exc:
        window.zmq_socket.close(0)
        raise ViewerError(f"meshcat server {zmq_url} does not answer: {exc}") from None
    connect_zmq()  # as meshcat does: a fresh socket after the URL request
    return meshcat.Visualizer(window=window)


class GuardedVisualizer:
    """A meshcat(-like) visualizer whose failures warn once and then do nothing.

    ``vis[path]`` gives a guarded node; ``set_object`` / ``set_transform`` /
    ``set_property`` / ``set_animation`` / ``delete`` go to the real node unless the viewer
    has failed. Any other attribute (``url``, ``open``, ``jupyter_cell``, ...) is the real
    visualizer's. ``alive`` says whether it still works; ``error`` holds the first failure.
    """

    _CALLS = ("set_object", "set_transform", "set_property", "set_animation", "delete")

    def __init__(self, vis: Any, what: str = "meshcat", *, path: tuple[str, ...] = (), state=None):
        self._vis, self._what, self._path = vis, what, path
        self._state = state if state is not None else {"error": None}

    @property
    def alive(self) -> bool:
        return self._state["error"] is None

    @property
    def error(self) -> BaseException | None:
        return self._state["error"]

    def fail(self, exc: BaseException) -> None:
        if self._state["error"] is None:
            self._state["error"] = exc
            warnings.warn(f"{self._what} viewer failed ({type(exc).__name__}: {exc}); "
                          "continuing without it", ViewerWarning, stacklevel=3)

    def __getitem__(self, path: str) -> GuardedVisualizer:
        try:
            node = self._vis[path]
        except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the caller
            self.fail(exc)
            node = None
        return GuardedVisualizer(node, self._what, path=(*self._path, path), state=self._state)

    def _call(self, name: str, *args, **kwargs):
        if self._state["error"] is not None or self._vis is None:
            return None
        try:
            return getattr(self._vis, name)(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - zmq errors, timeouts, OSError, ...
            self.fail(exc)
            return None

    def __getattr__(self, name: str):
        if name.startswith("_"):  # not set yet (copy / pickle): no recursion through _vis
            raise AttributeError(name)
        if name in GuardedVisualizer._CALLS:
            return lambda *a, **k: self._call(name, *a, **k)
        return getattr(self._vis, name)


def _is_live(vis: Any) -> bool:
    try:
        import meshcat  # lazy: meshcat only with a viewer
    except ImportError:  # pragma: no cover - meshcat is a dependency
        return False
    return isinstance(vis, meshcat.Visualizer)


class MeshcatView:
    """Mirror a MuJoCo model in meshcat and stream poses from ``MjData``.

    Args:
        model: the compiled model to mirror.
        vis: an existing ``meshcat.Visualizer`` (else a server is started on ``host``).
        host: address the meshcat server binds to (default loopback only; another
            address, e.g. ``"0.0.0.0"``, exposes the viewer and needs ``expose=True``).
        max_group: geoms in groups above this are skipped (MuJoCo shows 0-2 by default).
        prefix: root path of the scene in meshcat.
        guard: route calls through :class:`GuardedVisualizer` (a viewer failure warns
            once and the view becomes a no-op); ``None``: for live meshcat visualizers.
        timeout_s: send/receive timeout of the connection to a server this view starts.
    """

    def __init__(self, model: mujoco.MjModel, vis: Any | None = None, *, host: str = "127.0.0.1",
                 max_group: int = 2, prefix: str = "wamlab", guard: bool | None = None,
                 timeout_s: float = 2.0, expose: bool = False) -> None:
        self.server = None
        if vis is None:
            if host not in _LOOPBACK and not expose:
                raise ConfigError(
                    f"MeshcatView(host={host!r}) would expose the viewer beyond 127.0.0.1 "
                    "(loopback): pass expose=True to confirm, or use SSH port forwarding")
            self.server = start_server(host)
            try:
                vis = _connect(self.server[1], timeout_s)
            except BaseException:
                _stop_process_group(self.server[0])
                self.server = None
                raise
        if guard is None:
            guard = _is_live(vis)
        if guard and not isinstance(vis, GuardedVisualizer):
            vis = GuardedVisualizer(vis)
        self.vis = vis
        self.model = model
        self.prefix = prefix
        self.max_group = max_group
        self._bodies: list[int] = []  # bodies with at least one mirrored geom
        self._sent_static = False
        self._build()

    @property
    def alive(self) -> bool:
        """False once a guarded viewer has failed (updates are then skipped)."""
        return getattr(self.vis, "alive", True)

    def close(self) -> None:
        """Stop the server this view started (if any)."""
        if self.server is not None:
            _stop_process_group(self.server[0])
            self.server = None

    def _body_path(self, body_id: int) -> str:
        name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, body_id) or f"body{body_id}"
        return f"{self.prefix}/bodies/{name.replace('/', '_')}"

    def _build(self) -> None:
        # lazy: meshcat only with a viewer (wamlab.sim.view imports this module)
        import meshcat.geometry as mg

        m = self.model
        self.vis[self.prefix].delete()
        bodies = set()
        for g in range(m.ngeom):
            if m.geom_group[g] > self.max_group:
                continue
            rgba = m.mat_rgba[m.geom_matid[g]] if m.geom_matid[g] >= 0 else m.geom_rgba[g]
            if rgba[3] <= 0.0:
                continue
            parts = geom_primitives(m, g)
            if not parts:
                continue
            body = int(m.geom_bodyid[g])
            bodies.add(body)
            material = mg.MeshLambertMaterial(color=_rgba_to_hex(rgba), opacity=float(rgba[3]),
                                              transparent=bool(rgba[3] < 1.0))
            T_body_geom = _pose(m.geom_pos[g], _quat_to_mat(m.geom_quat[g]))
            gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
            base = f"{self._body_path(body)}/{gname.replace('/', '_')}"
            for suffix, geometry, T_part in parts:
                path = f"{base}/{suffix}" if suffix else base
                self.vis[path].set_object(geometry, material)
                self.vis[path].set_transform(T_body_geom @ T_part)
        self._bodies = sorted(bodies)
        self._moving = [b for b in self._bodies if m.body_weldid[b] != 0 or m.body_mocapid[b] >= 0]

    def update(self, data: mujoco.MjData) -> None:
        """Send the current pose of every moving body (static ones once)."""
        if not self.alive:
            return
        bodies = self._moving if self._sent_static else self._bodies
        for b in bodies:
            self.vis[self._body_path(b)].set_transform(_pose(data.xpos[b], data.xmat[b]))
        self._sent_static = True

    def set_arrows(self, name: str, origins: np.ndarray, vectors: np.ndarray, color: int = 0xFF3300) -> None:
        """Draw arrows (line segments) from ``origins`` [N,3] along ``vectors`` [N,3] (world frame)."""
        # lazy: meshcat only with a viewer (wamlab.sim.view imports this module)
        import meshcat.geometry as mg

        origins, vectors = np.asarray(origins, float), np.asarray(vectors, float)
        if origins.shape != vectors.shape or origins.ndim != 2 or origins.shape[1] != 3:
            raise ValueError(f"set_arrows({name!r}): origins and vectors must both be [N, 3], "
                             f"got {origins.shape} and {vectors.shape}")
        seg = np.empty((3, 2 * len(origins)), dtype=np.float32)
        seg[:, 0::2] = origins.T
        seg[:, 1::2] = (origins + vectors).T
        self.vis[f"{self.prefix}/overlays/{name}"].set_object(
            mg.LineSegments(mg.PointsGeometry(seg), mg.LineBasicMaterial(color=color)))

    def set_points(self, name: str, points: np.ndarray, color: int = 0x2266FF, size: float = 0.01) -> None:
        """Draw a point cloud [N,3] (world frame)."""
        # lazy: meshcat only with a viewer (wamlab.sim.view imports this module)
        import meshcat.geometry as mg

        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"set_points({name!r}): points must be [N, 3], got {pts.shape}")
        self.vis[f"{self.prefix}/overlays/{name}"].set_object(
            mg.Points(mg.PointsGeometry(pts.T), mg.PointsMaterial(size=size, color=color)))

    def set_marker(self, name: str, position: np.ndarray, radius: float = 0.03, color: int = 0x00CC44) -> None:
        """A sphere marking a target point."""
        # lazy: meshcat only with a viewer (wamlab.sim.view imports this module)
        import meshcat.geometry as mg

        path = f"{self.prefix}/overlays/{name}"
        self.vis[path].set_object(mg.Sphere(radius), mg.MeshLambertMaterial(color=color))
        T = np.eye(4)
        T[:3, 3] = position
        self.vis[path].set_transform(T)

    def url(self) -> str:
        return self.vis.url()

    def jupyter_cell(self, height: int = 400):
        return self.vis.jupyter_cell(height=height)


# ----------------------------------------------------------------------------------
# the server process (python -m wamlab.viz.meshcat_view --host H)


def _serve(host: str, parent: int | None = None) -> None:
    """Run meshcat's ZeroMQ/websocket bridge with its web server bound to ``host`` only;
    exit when process ``parent`` (the one that started this server) is gone."""
    if parent is not None:
        if os.getppid() != parent:  # it died while this process started
            return
        watch_parent(parent, lambda: os._exit(0))
    from meshcat.servers import zmqserver  # lazy: the server's own process imports it

    class LoopbackBridge(zmqserver.ZMQWebSocketBridge):
        def make_app(self):
            app = super().make_app()
            listen = app.listen

            def bound(port, *args, **kwargs):
                kwargs.setdefault("address", host)
                return listen(port, *args, **kwargs)

            app.listen = bound
            return app

    bridge = LoopbackBridge(host=host)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":  # pragma: no cover - exercised through start_server
    import argparse

    ap = argparse.ArgumentParser(description="meshcat server bound to one address")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--parent", type=int, default=None, help="exit when this PID is no longer the parent")
    args = ap.parse_args()
    _serve(args.host, args.parent)
