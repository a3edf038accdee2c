"""Live view of a MuJoCo scene in meshcat (DESIGN.md, "Live views").

:class:`MeshcatView` mirrors every visible geom of a compiled ``mujoco.MjModel`` into
a meshcat scene once (primitives as meshcat primitives, meshes as triangle meshes,
grouped under one node per body), then streams body poses from an ``MjData`` at every
:meth:`update`. Bodies welded to the world are sent once. Extra overlays: scene-flow
arrows (:meth:`set_arrows`), point clouds (:meth:`set_points`) and target markers
(:meth:`set_marker`).

The meshcat server listens on 127.0.0.1 only (meshcat 0.3's server has no bind option;
another ``host`` is refused rather than silently ignored — use SSH port forwarding). In a notebook, ``view.jupyter_cell()`` embeds the viewer.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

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


class MeshcatView:
    """Mirror a MuJoCo model in meshcat and stream poses from ``MjData``.

    Args:
        model: the compiled model to mirror.
        vis: an existing ``meshcat.Visualizer`` (else one is started on ``host``).
        host: address the meshcat server binds to (default loopback only).
        max_group: geoms in groups above this are skipped (MuJoCo shows 0-2 by default).
        prefix: root path of the scene in meshcat.
    """

    def __init__(self, model: mujoco.MjModel, vis: Any | None = None, *, host: str = "127.0.0.1",
                 max_group: int = 2, prefix: str = "wamlab") -> None:
        if vis is None:
            if host not in ("127.0.0.1", "localhost"):
                raise ValueError(
                    f"MeshcatView(host={host!r}): meshcat 0.3's server binds 127.0.0.1 only; "
                    "reach it from another machine with SSH port forwarding")
            import meshcat

            vis = meshcat.Visualizer()
        self.vis = vis
        self.model = model
        self.prefix = prefix
        self.max_group = max_group
        self._bodies: list[int] = []  # bodies with at least one mirrored geom
        self._sent_static = False
        self._build()

    def _body_path(self, body_id: int) -> str:
        name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, body_id) or f"body{body_id}"
        return f"{self.prefix}/bodies/{name.replace('/', '_')}"

    def _build(self) -> None:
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
        bodies = self._moving if self._sent_static else self._bodies
        for b in bodies:
            self.vis[self._body_path(b)].set_transform(_pose(data.xpos[b], data.xmat[b]))
        self._sent_static = True

    def set_arrows(self, name: str, origins: np.ndarray, vectors: np.ndarray, color: int = 0xFF3300) -> None:
        """Draw arrows (line segments) from ``origins`` [N,3] along ``vectors`` [N,3] (world frame)."""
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
        import meshcat.geometry as mg

        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"set_points({name!r}): points must be [N, 3], got {pts.shape}")
        self.vis[f"{self.prefix}/overlays/{name}"].set_object(
            mg.Points(mg.PointsGeometry(pts.T), mg.PointsMaterial(size=size, color=color)))

    def set_marker(self, name: str, position: np.ndarray, radius: float = 0.03, color: int = 0x00CC44) -> None:
        """A sphere marking a target point."""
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
