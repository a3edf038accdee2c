"""The unified head-root motion representation of Being-M0.7 (§3.2, App. A.3).

Being-M0.7 §3.2 converts every motion source (human mocap, egocentric video-motion,
humanoid robot odometry + forward kinematics) into one compact representation that keeps
only the **head** (the root, aligned with the egocentric camera), the **two hands** and the
**two feet**. Each sequence is **canonicalised**: the initial heading is removed and the
body is placed in a floor-centred frame. App. A.3 names two decoders of a motion frame
``m_t``: ``g(m_t) in R^3``, the *decoded* global head/root position, and ``l(m_t)``, "the
local positions of the two hands and two feet in the head/root frame" of "the 22D motion
representation", and defines the two geometry losses ``L_traj`` and ``L_local-vel`` on them.

The paper does not spell out the 22 dimensions. The hands and feet take 4 x 3 = 12, which
leaves 10 for the head. Position + 6D rotation is 9 and position + quaternion is 7; neither
is 10. The split that does give 22 with standard parts is the HumanML3D root
layout (yaw rate 1 + planar velocity 2 + height 1 = 4) plus a 6D head rotation (6). It also
explains why the paper says g(m) is *decoded* (it is integrated from velocities, as in
HumanML3D's root recovery) and why a separate global-trajectory loss pays off: errors in
per-frame velocities add up as drift in g(m), and L_traj penalises that drift. We use this
layout of ``m_t`` (canonical frame; m, rad, per frame)::

    dims   name         meaning
    0:2    PLANAR_VEL   head displacement on the floor plane, (p_t - p_{t-1}).xy, expressed
                        in the heading frame of frame t-1 (m / frame); 0 at t = 0
    2      HEIGHT       head height above the floor, p_t.z (m)
    3      YAW_RATE     heading change wrap(psi_t - psi_{t-1}) (rad / frame); 0 at t = 0
    4:10   ROT6D        head rotation relative to its heading frame, Rz(psi_t)^T R_t, as its
                        first two columns (forward, left) stacked: the continuous 6D encoding
                        of Zhou et al. (2019); it carries the head's pitch and roll
    10:13  LEFT_HAND    Rz(psi_t)^T (x - p_t): end-effector position relative to the head,
    13:16  RIGHT_HAND   in the head's heading (yaw-only) frame (m)
    16:19  LEFT_FOOT
    19:22  RIGHT_FOOT

Groups: ``HEAD_POS = 0:3`` (what g(m) integrates, together with YAW_RATE),
``HEAD_ROT = 3:10`` (yaw rate + 6D tilt), ``LOCAL_EE = 10:22`` (what l(m) returns).

Conventions
-----------
* **World input.** z is up and the floor is the plane ``z = floor_z``. ``head_rot`` columns
  are the head's forward (x), left (y) and up (z) axes (``wamlab.sim.embodiment.Keypoints``).
* **Heading** ``psi``: the yaw of the head's forward axis projected on the floor,
  ``atan2(f_y, f_x)``. When the forward axis is within 1e-6 rad of vertical the
  projection is undefined, and the head's up axis projected on the floor (times
  ``-sign(f_z)``) is used instead. That is the forward direction of a head pitched past
  vertical, so the heading stays defined.
* **Canonical frame.** Origin at the head's ground projection at frame 0,
  ``(p_0.x, p_0.y, floor_z)``; x along the head's heading at frame 0; z up. A world
  trajectory rotated about any vertical axis and shifted on the floor plane gives the
  same ``m``. (Shifting it vertically changes HEIGHT, on purpose, because the floor stays
  at ``floor_z``.)
* **Local end effectors** live in the *heading* (yaw-only) frame of the head. We did not
  use the full head frame, for three reasons. First, feet and hands then do not move when
  the head merely nods, so l(m) measures body configuration rather than gaze. Second, the
  head tilt is already in ROT6D, so the heading frame keeps the factors separate:
  trajectory (g), heading, tilt, end effectors. Third, it is the "root frame" of HumanML3D's
  rotation-invariant coordinates. Positions are taken *relative to the head*, so two bodies
  of different heights whose hands sit at the same place relative to their heads get the
  same hand terms.
* **Time** is the frame index of the sequence (Being-M0.7 uses 5 Hz). Frame 0 is the
  canonical origin, so its velocity terms are 0. A body standing still gives a constant
  ``m``.

Decoding inverts this exactly (to float precision): ``psi = cumsum(yaw_rate)``,
``p_xy = cumsum(Rz(psi_{t-1}) v_t)``, ``p_z = height``, ``R_t = Rz(psi_t) R6D^-1``, and
``x = p_t + Rz(psi_t) l``. Because g integrates over time, it needs the whole window from
its canonical frame 0. In training, decode the full window: clean context frames followed
by the predicted future frames.

API: ``MotionSpec``; ``encode_motion``; ``decode_head_position`` (g), ``decode_local_ee``
(l), ``decode_motion`` (numpy); ``head_position_torch`` / ``local_ee_torch`` (torch,
differentiable); ``traj_loss`` and ``local_vel_loss`` (App. A.3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from wamlab.sim.embodiment import Keypoints

__all__ = [
    "CanonicalFrame",
    "MotionSpec",
    "decode_head_position",
    "decode_local_ee",
    "decode_motion",
    "encode_motion",
    "head_position_torch",
    "heading_yaw",
    "local_ee_torch",
    "local_vel_loss",
    "rot6d_to_matrix",
    "stack_keypoints",
    "traj_loss",
]


class MotionSpec:
    """Layout of one 22D motion frame ``m_t`` (see the module docstring for the meaning)."""

    DIM: int = 22
    PLANAR_VEL = slice(0, 2)
    HEIGHT = slice(2, 3)
    YAW_RATE = slice(3, 4)
    ROT6D = slice(4, 10)
    LEFT_HAND = slice(10, 13)
    RIGHT_HAND = slice(13, 16)
    LEFT_FOOT = slice(16, 19)
    RIGHT_FOOT = slice(19, 22)
    HANDS = slice(10, 16)
    FEET = slice(16, 22)
    # groups named by the brief / the paper
    HEAD_POS = slice(0, 3)  # planar velocity + height: what g(m) integrates (with YAW_RATE)
    HEAD_ROT = slice(3, 10)  # yaw rate + 6D rotation relative to the heading frame
    LOCAL_EE = slice(10, 22)  # l(m): 4 end effectors x 3, in EE_NAMES order
    EE_NAMES: tuple[str, ...] = ("left_hand", "right_hand", "left_foot", "right_foot")
    NUM_EE: int = 4
    D_LOCAL: int = 12  # d_l of App. A.3
    NAMES: tuple[str, ...] = (
        "head_vel_x",
        "head_vel_y",
        "head_height",
        "head_yaw_rate",
        *(f"head_rot6d_{i}" for i in range(6)),
        *(
            f"{ee}_{ax}"
            for ee in ("left_hand", "right_hand", "left_foot", "right_foot")
            for ax in "xyz"
        ),
    )


assert len(MotionSpec.NAMES) == MotionSpec.DIM


@dataclass
class CanonicalFrame:
    """The world -> canonical map of one sequence: ``x_c = Rz(-yaw) (x - origin)``."""

    origin: np.ndarray  # [3] (head ground projection at frame 0, z = floor_z)
    yaw: float  # heading of the head at frame 0 (rad)

    def to_world(self, x: np.ndarray) -> np.ndarray:
        """Map canonical points ``[..., 3]`` back to world points."""
        return x @ _rot_z(self.yaw).T + self.origin

    def rot_to_world(self, R: np.ndarray) -> np.ndarray:
        """Map canonical rotations ``[..., 3, 3]`` back to world rotations."""
        return _rot_z(self.yaw) @ R


# ----------------------------------------------------------------------------- helpers


def _rot_z(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about z, ``[..., 3, 3]`` for yaw ``[...]``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def _wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def heading_yaw(head_rot: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Heading (rad) of head rotations ``[..., 3, 3]``: yaw of the forward axis on the floor.

    Falls back to ``-sign(f_z) * up`` projected on the floor when the forward axis ``f`` is
    (near) vertical (horizontal norm ``< eps``).
    """
    f = head_rot[..., :, 0]
    u = head_rot[..., :, 2]
    h = f[..., :2]
    fallback = -np.where(f[..., 2:3] >= 0, 1.0, -1.0) * u[..., :2]
    h = np.where(np.linalg.norm(h, axis=-1, keepdims=True) < eps, fallback, h)
    return np.arctan2(h[..., 1], h[..., 0])


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """6D rotation encoding ``[..., 6]`` (two stacked columns) -> matrices ``[..., 3, 3]``.

    Gram-Schmidt as in Zhou et al. (2019); exact for an encoding of a rotation matrix.
    """
    a, b = r6[..., 0:3], r6[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def stack_keypoints(keypoints: Sequence[Keypoints]) -> Keypoints:
    """Stack a sequence of per-frame ``Keypoints`` into one with ``[T, ...]`` fields."""
    if len(keypoints) == 0:
        raise ValueError("keypoints must hold at least one frame")
    return Keypoints(
        head_pos=np.stack([np.asarray(k.head_pos, np.float64) for k in keypoints]),
        head_rot=np.stack([np.asarray(k.head_rot, np.float64) for k in keypoints]),
        hands=np.stack([np.asarray(k.hands, np.float64) for k in keypoints]),
        feet=np.stack([np.asarray(k.feet, np.float64) for k in keypoints]),
    )


def _as_stacked(keypoints, head_pos, head_rot, hands, feet) -> Keypoints:
    if keypoints is not None:
        if any(a is not None for a in (head_pos, head_rot, hands, feet)):
            raise ValueError(
                "pass either keypoints or the arrays head_pos/head_rot/hands/feet, not both"
            )
        if isinstance(keypoints, Keypoints):
            kp = keypoints  # already stacked: fields [T, ...]
        else:
            kp = stack_keypoints(list(keypoints))
    else:
        if any(a is None for a in (head_pos, head_rot, hands, feet)):
            raise ValueError(
                "head_pos, head_rot, hands and feet are all required without keypoints"
            )
        kp = Keypoints(head_pos=head_pos, head_rot=head_rot, hands=hands, feet=feet)
    head_pos = np.asarray(kp.head_pos, np.float64)
    head_rot = np.asarray(kp.head_rot, np.float64)
    hands = np.asarray(kp.hands, np.float64)
    feet = np.asarray(kp.feet, np.float64)
    if head_pos.ndim != 2 or head_pos.shape[-1] != 3:
        raise ValueError(f"head_pos must be [T, 3], got {head_pos.shape}")
    T = head_pos.shape[0]
    if head_rot.shape != (T, 3, 3):
        raise ValueError(f"head_rot must be [T, 3, 3] with T={T}, got {head_rot.shape}")
    if hands.shape != (T, 2, 3):
        raise ValueError(f"hands must be [T, 2, 3] with T={T}, got {hands.shape}")
    if feet.shape != (T, 2, 3):
        raise ValueError(f"feet must be [T, 2, 3] with T={T}, got {feet.shape}")
    return Keypoints(head_pos=head_pos, head_rot=head_rot, hands=hands, feet=feet)


# ----------------------------------------------------------------------------- encode


def encode_motion(
    keypoints: Sequence[Keypoints] | Keypoints | None = None,
    *,
    head_pos: np.ndarray | None = None,
    head_rot: np.ndarray | None = None,
    hands: np.ndarray | None = None,
    feet: np.ndarray | None = None,
    floor_z: float = 0.0,
    return_frame: bool = False,
) -> np.ndarray | tuple[np.ndarray, CanonicalFrame]:
    """World keypoints of one sequence -> canonical 22D motion ``m [T, 22]`` (float64).

    Args:
        keypoints: a sequence of per-frame ``Keypoints``, or one ``Keypoints`` whose fields
            are stacked ``[T, ...]``. Alternatively pass the arrays by keyword:
        head_pos: ``[T, 3]`` world head positions.
        head_rot: ``[T, 3, 3]`` world head rotations (columns forward, left, up).
        hands: ``[T, 2, 3]`` world (left, right) hand positions.
        feet: ``[T, 2, 3]`` world (left, right) foot positions.
        floor_z: height of the floor plane in the world (canonical z = 0).
        return_frame: also return the ``CanonicalFrame`` (to map decodes back to the world).
    """
    kp = _as_stacked(keypoints, head_pos, head_rot, hands, feet)
    T = kp.head_pos.shape[0]

    # canonicalise: remove the initial heading, origin at the head's initial ground projection
    yaw0 = float(heading_yaw(kp.head_rot[0]))
    origin = np.array([kp.head_pos[0, 0], kp.head_pos[0, 1], floor_z])
    frame = CanonicalFrame(origin=origin, yaw=yaw0)
    Rc = _rot_z(-yaw0)
    p = (kp.head_pos - origin) @ Rc.T  # [T, 3]
    R = Rc @ kp.head_rot  # [T, 3, 3]
    ee = np.concatenate([kp.hands, kp.feet], axis=1)  # [T, 4, 3]
    ee = (ee - origin) @ Rc.T

    psi = heading_yaw(R)  # [T]; psi[0] = 0 up to rounding
    psi_prev = np.concatenate([[0.0], psi[:-1]])
    p_prev = np.concatenate([p[:1], p[:-1]], axis=0)
    H_prev = _rot_z(psi_prev)  # [T, 3, 3]
    H = _rot_z(psi)

    m = np.zeros((T, MotionSpec.DIM))
    dp = p - p_prev
    dp[:, 2] = 0.0
    v = np.einsum("tji,tj->ti", H_prev, dp)  # Rz(psi_{t-1})^T dp
    m[:, MotionSpec.PLANAR_VEL] = v[:, :2]
    m[:, MotionSpec.HEIGHT] = p[:, 2:3]
    m[:, MotionSpec.YAW_RATE] = _wrap(psi - psi_prev)[:, None]
    R_rel = np.einsum("tji,tjk->tik", H, R)  # Rz(psi_t)^T R_t
    m[:, MotionSpec.ROT6D] = np.concatenate([R_rel[:, :, 0], R_rel[:, :, 1]], axis=-1)
    local = np.einsum("tji,tej->tei", H, ee - p[:, None, :])  # Rz(psi_t)^T (x - p_t)
    m[:, MotionSpec.LOCAL_EE] = local.reshape(T, 12)
    return (m, frame) if return_frame else m


# ----------------------------------------------------------------------------- decode (numpy)


def _check_m(m, name: str = "m") -> None:
    if m.ndim < 2 or m.shape[-1] != MotionSpec.DIM:
        raise ValueError(f"{name} must be [..., T, {MotionSpec.DIM}], got {tuple(m.shape)}")


def _decode_heading(m: np.ndarray) -> np.ndarray:
    return np.cumsum(m[..., 3], axis=-1)


def decode_head_position(m: np.ndarray) -> np.ndarray:
    """g(m): the global head position in the canonical frame, ``[..., T, 22] -> [..., T, 3]``.

    Integrates YAW_RATE and PLANAR_VEL from frame 0 of the window (App. A.3's g).
    """
    m = np.asarray(m, np.float64)
    _check_m(m)
    psi = _decode_heading(m)
    psi_prev = psi - m[..., 3]
    c, s = np.cos(psi_prev), np.sin(psi_prev)
    vx, vy = m[..., 0], m[..., 1]
    x = np.cumsum(c * vx - s * vy, axis=-1)
    y = np.cumsum(s * vx + c * vy, axis=-1)
    return np.stack([x, y, m[..., 2]], axis=-1)


def decode_local_ee(m: np.ndarray) -> np.ndarray:
    """l(m): local (left hand, right hand, left foot, right foot) positions, ``[..., T, 4, 3]``."""
    m = np.asarray(m)
    _check_m(m)
    return m[..., MotionSpec.LOCAL_EE].reshape(*m.shape[:-1], 4, 3)


def decode_motion(m: np.ndarray, frame: CanonicalFrame | None = None) -> Keypoints:
    """Motion ``[T, 22]`` -> stacked ``Keypoints`` in the canonical frame (or the world if ``frame``).

    For visualisation. ``encode_motion(decode_motion(m))`` reproduces ``m``.
    """
    m = np.asarray(m, np.float64)
    _check_m(m)
    if m.ndim != 2:
        raise ValueError(f"m must be [T, 22] for decode_motion, got {m.shape}")
    p = decode_head_position(m)
    H = _rot_z(_decode_heading(m))  # [T, 3, 3]
    R = H @ rot6d_to_matrix(m[:, MotionSpec.ROT6D])
    ee = p[:, None, :] + np.einsum("tij,tej->tei", H, decode_local_ee(m))
    if frame is not None:
        p, R, ee = frame.to_world(p), frame.rot_to_world(R), frame.to_world(ee)
    return Keypoints(head_pos=p, head_rot=R, hands=ee[:, 0:2], feet=ee[:, 2:4])


# ----------------------------------------------------------------------------- decode (torch)


def head_position_torch(m: Tensor) -> Tensor:
    """Differentiable g(m): ``[..., T, 22] -> [..., T, 3]`` (same math as ``decode_head_position``)."""
    _check_m(m)
    yaw_rate = m[..., 3]
    psi_prev = torch.cumsum(yaw_rate, dim=-1) - yaw_rate
    c, s = torch.cos(psi_prev), torch.sin(psi_prev)
    vx, vy = m[..., 0], m[..., 1]
    x = torch.cumsum(c * vx - s * vy, dim=-1)
    y = torch.cumsum(s * vx + c * vy, dim=-1)
    return torch.stack([x, y, m[..., 2]], dim=-1)


def local_ee_torch(m: Tensor) -> Tensor:
    """Differentiable l(m): ``[..., T, 22] -> [..., T, 4, 3]``."""
    _check_m(m)
    return m[..., MotionSpec.LOCAL_EE].reshape(*m.shape[:-1], 4, 3)


# ----------------------------------------------------------------------------- losses (App. A.3)


def _frame_mask(mask: Tensor | None, m: Tensor) -> Tensor:
    lead = m.shape[:-1]
    if mask is None:
        return torch.ones(lead, dtype=torch.bool, device=m.device)
    if tuple(mask.shape) != tuple(lead):
        raise ValueError(
            f"mask must have shape {tuple(lead)} (the leading dims of m), got {tuple(mask.shape)}"
        )
    return mask.to(device=m.device, dtype=torch.bool)


def _check_pair(m_hat: Tensor, m: Tensor) -> None:
    _check_m(m_hat, "m_hat")
    _check_m(m, "m")
    if m_hat.shape != m.shape:
        raise ValueError(
            f"m_hat and m must have the same shape, got {tuple(m_hat.shape)} and {tuple(m.shape)}"
        )


def traj_loss(m_hat: Tensor, m: Tensor, mask: Tensor | None = None) -> Tensor:
    """L_traj = 1/|Omega_M| sum_{t in Omega_M} || g(m_hat_t) - g(m_t) ||_2   (App. A.3).

    Args:
        m_hat: ``[..., T, 22]`` clean-motion estimate ``m_hat_0 = m_tau - tau u`` for the
            full window (context frames included, since g integrates from frame 0).
        m: ``[..., T, 22]`` target motion.
        mask: ``[..., T]`` bool, the set Omega_M (valid, motion-available target frames);
            ``None`` means every frame. The mean runs over every selected (sample, frame).
    Returns a scalar; 0 when Omega_M is empty.
    """
    _check_pair(m_hat, m)
    keep = _frame_mask(mask, m)
    err = torch.linalg.vector_norm(head_position_torch(m_hat) - head_position_torch(m), dim=-1)
    n = keep.sum()
    return torch.where(keep, err, torch.zeros_like(err)).sum() / n.clamp(min=1)


def local_vel_loss(m_hat: Tensor, m: Tensor, mask: Tensor | None = None) -> Tensor:
    """L_local-vel = 1/(|Omega_M^D| d_l) sum_{t in Omega_M^D} ||Dl(m_hat_t) - Dl(m_t)||_2^2  (App. A.3).

    ``Dl(m_t) = l(m_t) - l(m_{t-1})`` and ``Omega_M^D`` holds the frames ``t >= 1`` whose own
    mask and the previous frame's mask are both set; ``d_l = 12``.

    Args:
        m_hat, m: ``[..., T, 22]``.
        mask: ``[..., T]`` bool per-frame validity (``b_t``, ``t in Q``, ``r^M``); ``None`` = all.
    Returns a scalar; 0 when Omega_M^D is empty.
    """
    _check_pair(m_hat, m)
    keep = _frame_mask(mask, m)
    l_hat, l_tgt = local_ee_torch(m_hat).flatten(-2), local_ee_torch(m).flatten(-2)
    d_hat = l_hat[..., 1:, :] - l_hat[..., :-1, :]
    d_tgt = l_tgt[..., 1:, :] - l_tgt[..., :-1, :]
    pair = keep[..., 1:] & keep[..., :-1]
    sq = ((d_hat - d_tgt) ** 2).sum(dim=-1)
    n = pair.sum()
    return torch.where(pair, sq, torch.zeros_like(sq)).sum() / (n.clamp(min=1) * MotionSpec.D_LOCAL)
