"""Pinhole camera geometry for MuJoCo cameras: intrinsics, extrinsics, (back)projection, jitter.

Conventions (used by every wamlab module that touches pixels):

* **Camera frame = OpenCV**: x right, y down, z forward (along the optical axis). MuJoCo
  cameras look along their local **-z** with **y up** (x right), so
  ``R_world_cam = data.cam_xmat @ diag(1, -1, -1)``.
* **Pose** ``T_world_cam [4, 4]`` maps camera coordinates to world coordinates:
  ``p_world = R @ p_cam + t`` with ``t = data.cam_xpos`` (the optical centre).
* **Pixels**: ``uv = (u, v) = (column, row)`` in continuous image coordinates with the
  origin at the top-left corner of the top-left pixel, so pixel ``[row i, col j]`` has
  its centre at ``(j + 0.5, i + 0.5)``. Images are row 0 = top (as ``mujoco.Renderer``
  returns them).
* **Depth** is the z coordinate in the camera frame (distance along the optical axis,
  what ``mujoco.Renderer`` depth rendering returns), in metres.
* **Intrinsics** from MuJoCo's ``fovy``, the full *vertical* field of view in degrees:
  ``f = (H / 2) / tan(fovy / 2)`` with square pixels (``fx = fy``) and the principal point
  at the image centre ``(W / 2, H / 2)``. Cameras that set ``sensorsize`` (with
  ``focal``/``principal``) use MuJoCo's physical intrinsics instead; the classic OpenGL
  renderer maps the whole sensor onto the image (non-square pixels if the aspects differ).

Shapes: points are ``[..., 3]``; ``project`` returns ``uv [..., 2]`` and ``depth [...]``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from wamlab.sim.transforms import axis_angle_to_quat, quat_mul

__all__ = [
    "MJ_TO_CV",
    "backproject",
    "camera_pose",
    "intrinsics",
    "jitter_camera",
    "pixel_centers",
    "project",
    "restore_camera",
]

MJ_TO_CV = np.diag([1.0, -1.0, -1.0])
"""Right-multiplying a MuJoCo camera rotation (x right, y up, z back) gives the OpenCV one."""


def _camera_id(model: mujoco.MjModel, cam_id: int | str) -> int:
    if isinstance(cam_id, str):
        cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_id)
        if cid < 0:
            raise ValueError(f"cam_id: no camera named {cam_id!r} in the model")
        return cid
    cid = int(cam_id)
    if not 0 <= cid < model.ncam:
        raise ValueError(f"cam_id must be in [0, {model.ncam}), got {cid}")
    return cid


def intrinsics(model: mujoco.MjModel, cam_id: int | str, width: int, height: int) -> np.ndarray:
    """Pinhole matrix ``K [3, 3]`` (pixels) of camera ``cam_id`` rendered at ``width x height``."""
    cid = _camera_id(model, cam_id)
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive, got {width} x {height}")
    if hasattr(model, "cam_projection") and int(model.cam_projection[cid]) != 0:
        raise ValueError(f"cam_id {cid} is orthographic; only perspective cameras have a pinhole K")
    sensor = np.asarray(model.cam_sensorsize[cid], np.float64)
    if sensor[1] > 0:
        # physical intrinsics: focal (fx, fy) and principal offset (px, py) in sensor length
        # units. MuJoCo's OpenGL frustum spans the whole sensor whatever the image aspect
        # (x in [px - sw/2, px + sw/2] / fx, y_up in [-(sh/2 + py), sh/2 - py] / fy)
        fx_m, fy_m, px, py = (float(x) for x in model.cam_intrinsic[cid])
        sw, sh = float(sensor[0]), float(sensor[1])
        fx, fy = fx_m * width / sw, fy_m * height / sh
        cx = width * (sw / 2 - px) / sw
        cy = height * (sh / 2 - py) / sh
    else:
        fy = (height / 2.0) / np.tan(np.deg2rad(float(model.cam_fovy[cid])) / 2.0)
        fx = fy
        cx, cy = width / 2.0, height / 2.0
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_pose(model: mujoco.MjModel, data: mujoco.MjData, cam_id: int | str) -> np.ndarray:
    """``T_world_cam [4, 4]`` in the OpenCV convention, from ``data.cam_xpos/cam_xmat``.

    Requires the kinematics to be current (``mj_forward`` or ``mj_kinematics`` + ``mj_camlight``).
    """
    cid = _camera_id(model, cam_id)
    T = np.eye(4)
    T[:3, :3] = np.asarray(data.cam_xmat[cid], np.float64).reshape(3, 3) @ MJ_TO_CV
    T[:3, 3] = data.cam_xpos[cid]
    return T


def _check_K_T(K: np.ndarray, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, np.float64)
    T_world_cam = np.asarray(T_world_cam, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be [3, 3], got {K.shape}")
    if T_world_cam.shape != (4, 4):
        raise ValueError(f"T_world_cam must be [4, 4], got {T_world_cam.shape}")
    return K, T_world_cam


def project(
    points_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points ``[..., 3]`` -> pixel coordinates ``uv [..., 2]`` and camera depth ``[...]``.

    Points with ``depth <= 0`` (at or behind the camera plane) get ``uv = nan``.
    """
    K, T = _check_K_T(K, T_world_cam)
    p = np.asarray(points_world, np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points_world must be [..., 3], got {p.shape}")
    pc = (p - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-vector form
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[..., 0] / z + K[0, 1] * pc[..., 1] / z + K[0, 2]
        v = K[1, 1] * pc[..., 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=-1)
    uv[z <= 0] = np.nan
    return uv, z


def pixel_centers(height: int, width: int) -> np.ndarray:
    """``uv [H, W, 2]`` of every pixel centre: ``uv[i, j] = (j + 0.5, i + 0.5)``."""
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    return np.stack([u, v], axis=-1)


def backproject(
    depth_image: np.ndarray,
    K: np.ndarray,
    T_world_cam: np.ndarray,
    uv: np.ndarray | None = None,
) -> np.ndarray:
    """Lift pixels with their depth to world points.

    Args:
        depth_image: ``[H, W]`` camera-z depth in metres.
        K, T_world_cam: intrinsics and OpenCV camera-to-world pose.
        uv: ``[..., 2]`` pixel coordinates to lift; the depth is read at the pixel that
            contains each one (``floor``). ``None`` lifts every pixel centre.
    Returns ``[H, W, 3]`` (``uv=None``) or ``[..., 3]`` world points.
    """
    K, T = _check_K_T(K, T_world_cam)
    depth_image = np.asarray(depth_image, np.float64)
    if depth_image.ndim != 2:
        raise ValueError(f"depth_image must be [H, W], got {depth_image.shape}")
    H, W = depth_image.shape
    if uv is None:
        uv = pixel_centers(H, W)
        z = depth_image
    else:
        uv = np.asarray(uv, np.float64)
        if uv.shape[-1] != 2:
            raise ValueError(f"uv must be [..., 2], got {uv.shape}")
        col = np.floor(uv[..., 0]).astype(np.int64)
        row = np.floor(uv[..., 1]).astype(np.int64)
        if np.any((col < 0) | (col >= W) | (row < 0) | (row >= H)):
            raise ValueError("uv has coordinates outside the depth image")
        z = depth_image[row, col]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    pc = np.stack([x * z, y * z, z], axis=-1)
    return pc @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------- jitter


def jitter_camera(
    model: mujoco.MjModel,
    cam_id: int | str,
    rng: np.random.Generator,
    pos_std: float = 0.01,
    rot_std_deg: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Perturb ``model.cam_pos/cam_quat`` of one camera in place (FLOMO/LaST camera OOD axis).

    The position gets isotropic Gaussian noise of ``pos_std`` metres (in the parent body
    frame). The orientation is right-multiplied by a rotation whose rotation vector is
    Gaussian with ``rot_std_deg`` degrees per axis (so the noise is in the camera's own
    frame). Call ``mj_forward`` afterwards so ``data.cam_x*`` follow.

    Returns the nominal ``(cam_pos [3], cam_quat [4])`` for ``restore_camera``.
    """
    cid = _camera_id(model, cam_id)
    if pos_std < 0 or rot_std_deg < 0:
        raise ValueError(f"pos_std and rot_std_deg must be >= 0, got {pos_std}, {rot_std_deg}")
    nominal = (model.cam_pos[cid].copy(), model.cam_quat[cid].copy())
    model.cam_pos[cid] = nominal[0] + rng.normal(0.0, pos_std, size=3)
    dq = axis_angle_to_quat(rng.normal(0.0, np.deg2rad(rot_std_deg), size=3))
    q = quat_mul(nominal[1], dq)
    model.cam_quat[cid] = q / np.linalg.norm(q)
    return nominal


def restore_camera(
    model: mujoco.MjModel, cam_id: int | str, nominal: tuple[np.ndarray, np.ndarray]
) -> None:
    """Undo ``jitter_camera``: write the nominal ``(cam_pos, cam_quat)`` back."""
    cid = _camera_id(model, cam_id)
    model.cam_pos[cid] = nominal[0]
    model.cam_quat[cid] = nominal[1]
