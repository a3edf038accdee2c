"""Offscreen rendering of named MuJoCo cameras: RGB, metric depth and body segmentation.

``Renderer`` wraps ``mujoco.Renderer`` (one per image size, shared by every camera of
that size). On construction it sets ``model.vis.quality.shadowsize = 0`` and
``model.vis.quality.offsamples = 0`` **in place on the model**. DESIGN.md ("Simulation",
"Rendering") measured shadows and multisampling as ~30x slower at 64x64 on this CPU, and
both settings must be fixed before an OpenGL context is made. The offscreen framebuffer
(``model.vis.global_.offwidth/offheight``) is enlarged when a requested size needs it.

Outputs of ``Renderer.render(data, camera, rgb=True, depth=False, segmentation=False)``,
a ``Frame``:

* ``rgb``  ``uint8 [H, W, 3]``, row 0 = top of the image;
* ``depth`` ``float32 [H, W]``: metres along the optical axis (camera z, see
  ``wamlab.sim.camera``). Background pixels read the far clipping distance
  ``model.vis.map.zfar * model.stat.extent``;
* ``seg`` ``int32 [H, W]``: the **body id** per pixel, -1 for background. MuJoCo's
  segmentation gives ``[H, W, 2]`` = (object id, object type) per pixel. Pixels whose
  type is ``mjOBJ_GEOM`` map to ``model.geom_bodyid[object id]``; any other type (sites,
  skins, flexes, decor) and the background (-1, -1) map to -1. Geoms of the world body
  (the floor, static furniture) get body 0.
* ``K [3, 3]`` and ``T_world_cam [4, 4]`` (OpenCV convention) of that camera and size.

Cameras are addressed by a wamlab name ("head", "wrist_left", ...) mapped to a MuJoCo
camera name, or directly by the MuJoCo name. Use ``close()`` or a ``with`` block to free
the OpenGL contexts. Set ``MUJOCO_GL=egl`` before mujoco is first imported (this module
does ``os.environ.setdefault``).
"""

from __future__ import annotations

import os
import platform

os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Mapping, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from wamlab.sim.camera import camera_pose, intrinsics  # noqa: E402


def ensure_headless_gl() -> str:
    """Make mujoco.Renderer use EGL when mujoco was imported before MUJOCO_GL was set.

    MuJoCo picks its OpenGL backend once, when ``mujoco`` is first imported. A notebook
    that runs ``import mujoco`` before ``import wamlab`` on a machine without a display
    would otherwise get GLFW and fail with "an OpenGL platform library has not been
    loaded". On Linux without ``DISPLAY``, when MuJoCo chose GLFW by default, this
    switches its context class to EGL (the same thing ``MUJOCO_GL=egl`` selects).
    Returns the backend in use.
    """
    # lazy: which GL backend module loads is decided here, at run time
    from mujoco.rendering.classic import gl_context

    chosen = getattr(gl_context, "_MUJOCO_GL", "")
    if platform.system() != "Linux" or os.environ.get("DISPLAY") or chosen not in ("", "glfw"):
        return chosen or "glfw"
    if getattr(gl_context, "_wamlab_switched", False):
        return "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from mujoco.egl import GLContext  # lazy: loads EGL, and only after PYOPENGL_PLATFORM is set

    gl_context.GLContext = GLContext
    gl_context._wamlab_switched = True
    return "egl"

__all__ = ["Frame", "Renderer", "segmentation_to_body"]


@dataclass
class Frame:
    """One rendered camera view; unrequested outputs are ``None``."""

    camera: str
    rgb: np.ndarray | None  # uint8 [H, W, 3]
    depth: np.ndarray | None  # float32 [H, W], metres (camera z)
    seg: np.ndarray | None  # int32 [H, W], body id, -1 background
    K: np.ndarray  # [3, 3]
    T_world_cam: np.ndarray  # [4, 4], OpenCV camera -> world


def segmentation_to_body(seg_raw: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """MuJoCo segmentation ``[H, W, 2]`` (objid, objtype) -> body id ``int32 [H, W]`` (-1 = none)."""
    seg_raw = np.asarray(seg_raw)
    if seg_raw.ndim != 3 or seg_raw.shape[-1] != 2:
        raise ValueError(f"seg_raw must be [H, W, 2] (objid, objtype), got {seg_raw.shape}")
    objid, objtype = seg_raw[..., 0], seg_raw[..., 1]
    is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0) & (objid < model.ngeom)
    body = np.full(objid.shape, -1, dtype=np.int32)
    body[is_geom] = np.asarray(model.geom_bodyid, np.int32)[objid[is_geom]]
    return body


class Renderer:
    """Render several named cameras of one model at (by default) 64x64.

    Args:
        model: the compiled model (its ``vis.quality`` is modified, see the module docstring).
        cameras: ``{wamlab_name: mujoco_camera_name_or_id}``, or a sequence of MuJoCo camera
            names (used as their own names), or ``None`` for every camera of the model
            (unnamed ones become ``"camera<i>"``).
        width, height: default image size.
        sizes: optional per-camera ``{name: (height, width)}`` overrides.
        max_geom: scene capacity passed to ``mujoco.Renderer``.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cameras: Mapping[str, str | int] | Sequence[str] | None = None,
        width: int = 64,
        height: int = 64,
        sizes: Mapping[str, tuple[int, int]] | None = None,
        max_geom: int = 10000,
    ) -> None:
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive, got {width} x {height}")
        ensure_headless_gl()
        self.model = model
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        if cameras is None:
            cameras = {
                mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) or f"camera{i}": i
                for i in range(model.ncam)
            }
        elif not isinstance(cameras, Mapping):
            cameras = {n: n for n in cameras}
        self._cam_ids: dict[str, int] = {}
        for name, mj_cam in cameras.items():
            if isinstance(mj_cam, str):
                cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, mj_cam)
            else:
                cid = int(mj_cam) if 0 <= int(mj_cam) < model.ncam else -1
            if cid < 0:
                raise ValueError(f"cameras: no MuJoCo camera {mj_cam!r} (for {name!r})")
            self._cam_ids[name] = cid
        self._sizes: dict[str, tuple[int, int]] = {n: (height, width) for n in self._cam_ids}
        for name, hw in (sizes or {}).items():
            if name not in self._cam_ids:
                raise ValueError(f"sizes: unknown camera {name!r}; known: {sorted(self._cam_ids)}")
            h, w = int(hw[0]), int(hw[1])
            if h <= 0 or w <= 0:
                raise ValueError(f"sizes[{name!r}] must be a positive (height, width), got {hw}")
            self._sizes[name] = (h, w)
        self._max_geom = max_geom
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._K: dict[str, np.ndarray] = {}

    # -- cameras
    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._cam_ids)

    def camera_id(self, camera: str) -> int:
        if camera not in self._cam_ids:
            raise ValueError(f"camera: unknown camera {camera!r}; known: {sorted(self._cam_ids)}")
        return self._cam_ids[camera]

    def size(self, camera: str) -> tuple[int, int]:
        """``(height, width)`` of a camera's images."""
        self.camera_id(camera)
        return self._sizes[camera]

    def intrinsics(self, camera: str) -> np.ndarray:
        """``K [3, 3]`` of a camera at its image size (see ``wamlab.sim.camera.intrinsics``)."""
        if camera not in self._K:
            h, w = self.size(camera)
            self._K[camera] = intrinsics(self.model, self.camera_id(camera), w, h)
        return self._K[camera].copy()

    def camera_pose(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """``T_world_cam [4, 4]`` (OpenCV) of a camera from the current ``data``."""
        return camera_pose(self.model, data, self.camera_id(camera))

    # -- rendering
    def _renderer(self, hw: tuple[int, int]) -> mujoco.Renderer:
        r = self._renderers.get(hw)
        if r is None:
            h, w = hw
            g = self.model.vis.global_
            g.offheight = max(int(g.offheight), h)
            g.offwidth = max(int(g.offwidth), w)
            r = mujoco.Renderer(self.model, height=h, width=w, max_geom=self._max_geom)
            self._renderers[hw] = r
        return r

    def render(
        self,
        data: mujoco.MjData,
        camera: str,
        *,
        rgb: bool = True,
        depth: bool = False,
        segmentation: bool = False,
        scene_option: mujoco.MjvOption | None = None,
    ) -> Frame:
        """Render one camera from the current ``data`` (kinematics must be current)."""
        cid = self.camera_id(camera)
        r = self._renderer(self._sizes[camera])
        r.update_scene(data, camera=cid, scene_option=scene_option)
        out_rgb = out_depth = out_seg = None
        if rgb:
            r.disable_depth_rendering()
            r.disable_segmentation_rendering()
            out_rgb = r.render().copy()
        if depth:
            r.enable_depth_rendering()
            out_depth = r.render().copy()
            r.disable_depth_rendering()
        if segmentation:
            r.enable_segmentation_rendering()
            out_seg = segmentation_to_body(r.render(), self.model)
            r.disable_segmentation_rendering()
        return Frame(
            camera=camera,
            rgb=out_rgb,
            depth=out_depth,
            seg=out_seg,
            K=self.intrinsics(camera),
            T_world_cam=self.camera_pose(data, camera),
        )

    def render_all(self, data: mujoco.MjData, **kwargs) -> dict[str, Frame]:
        """``render`` every camera; keyword arguments as for ``render``."""
        return {name: self.render(data, name, **kwargs) for name in self._cam_ids}

    # -- lifetime
    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
