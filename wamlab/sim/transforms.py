"""Rotations for the simulator: quaternions, rotation matrices, axis-angle vectors.

Quaternions are ``(w, x, y, z)``, MuJoCo's order. Matrices rotate column vectors
(``p_world = R @ p_local``). Angles are in radians. Every sim module that needs one of
these conversions takes it from here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import mujoco
import numpy as np

# ----------------------------------------------------------------------------- quaternions


def quat_to_mat(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (MuJoCo's order)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q if q[0] >= 0 else -q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


# ----------------------------------------------------------------------------- axis-angle


def axis_angle_to_mat(v) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``v`` (angle = |v|), by Rodrigues' formula."""
    v = np.asarray(v, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = v / angle
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def axis_angle_to_quat(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion of the axis-angle vector ``rotvec`` (angle = |rotvec|)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = rotvec / angle
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def rotation_error(r_target: np.ndarray, r_current: np.ndarray) -> np.ndarray:
    """Axis-angle ``e`` (angle in [0, pi]) with ``r_target = exp([e]) r_current``.

    Computed from the quaternion of ``r_target r_current^T`` (``2 atan2(|v|, w)``), which
    stays accurate near 0 and 180 degrees.
    """
    q = mat_to_quat(r_target @ r_current.T)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return np.zeros(3)
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


# ----------------------------------------------------------------------------- elementary rotations


def rot_x(a: float) -> np.ndarray:
    """Rotation matrix about x by ``a``."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation matrix about y by ``a``."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about z by ``a``."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def yaw_mat(yaw: float) -> np.ndarray:
    """Rotation about world z by ``yaw`` (numpy trigonometry, as the controllers use it)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_quat(yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``yaw`` about +z."""
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


def euler_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    q = np.zeros(4)
    mat = rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)
    mujoco.mju_mat2Quat(q, mat.ravel())
    return q


# ----------------------------------------------------------------------------- cameras


def camera_quat(forward: np.ndarray, up: Sequence[float]) -> np.ndarray:
    """Quaternion of a MuJoCo camera (looks along its -z, image up = +y) looking along ``forward``.

    ``forward`` and ``up`` are in the parent frame; the result has ``w >= 0``.
    """
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, f)
    return mat_to_quat(np.stack([right, cam_up, -f], axis=1))


def look_at_quat(eye: Sequence[float], target: Sequence[float],
                 up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Quaternion of a MuJoCo camera at ``eye`` looking at ``target`` (``up``: default world z)."""
    return camera_quat(np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64), up)


__all__ = [
    "quat_to_mat", "mat_to_quat", "quat_mul", "axis_angle_to_mat", "axis_angle_to_quat",
    "rotation_error", "rot_x", "rot_y", "rot_z", "yaw_mat", "yaw_quat", "euler_quat",
    "camera_quat", "look_at_quat",
]
