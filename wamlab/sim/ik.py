"""Damped least-squares inverse kinematics, and the end-effector mode of the action interface.

DESIGN.md, "Simulation": the robot's native action is upper-body joint targets
(RISE / Being-M0.7); FLOMO and LaST act in end-effector space (a relative EE pose per
arm plus the gripper). ``ee_delta_to_joint_targets`` maps the second onto the first by
solving IK with damped least squares (DLS, a.k.a. Levenberg-Marquardt):

    dq = J^T (J J^T + lambda^2 I)^-1 e,

where ``e`` stacks the position error and ``rot_weight`` times the rotation error
(axis-angle of ``R_target R^T``) in the world frame, and ``J`` is the matching 6 x n
site/body Jacobian from ``mujoco.mj_jacSite`` / ``mj_jacBody`` restricted to the chosen
dofs. Steps are clipped to ``max_step`` (rad) and joints to their ranges.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from wamlab.sim.transforms import axis_angle_to_mat, rotation_error


class ArmKinematics(Protocol):
    """What ``ee_delta_to_joint_targets`` needs from a robot (``G1Robot`` provides it)."""

    @property
    def upper_body_joint_names(self) -> list[str]: ...
    def ee_pose(self, model, data, side: str) -> tuple[np.ndarray, np.ndarray]: ...
    def heading_rot(self, data) -> np.ndarray: ...
    def arm_joint_names(self, side: str) -> list[str]: ...
    def palm_site(self, side: str) -> str: ...
    def scratch_data(self, model) -> mujoco.MjData: ...
    def upper_body_targets(self, data) -> np.ndarray: ...

# ----------------------------------------------------------------------------- targets and dofs

_HINGE_SLIDE = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


def _resolve_frame(model, name: str | int, kind: str) -> tuple[str, int]:
    """(``"site"`` | ``"body"``, id) of ``name``; ``kind="auto"`` tries a site first."""
    if isinstance(name, (int, np.integer)):
        if kind not in ("site", "body"):
            raise ValueError("an integer target id needs kind='site' or kind='body'")
        return kind, int(name)
    for k, obj in (("site", mujoco.mjtObj.mjOBJ_SITE), ("body", mujoco.mjtObj.mjOBJ_BODY)):
        if kind in (k, "auto"):
            i = mujoco.mj_name2id(model, obj, name)
            if i >= 0:
                return k, i
    raise ValueError(
        f"site_or_body: no {'site or body' if kind == 'auto' else kind} named {name!r} in the model"
    )


def _frame_pose(data, kind: str, i: int) -> tuple[np.ndarray, np.ndarray]:
    if kind == "site":
        return data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()
    return data.xpos[i].copy(), data.xmat[i].reshape(3, 3).copy()


def joint_dofs(model, joints: Sequence[str | int]) -> tuple[np.ndarray, np.ndarray]:
    """(dof ids, qpos addresses) of hinge/slide ``joints`` given by name or id."""
    dofs, qadr = [], []
    for j in joints:
        jid = (
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) if isinstance(j, str) else int(j)
        )
        if jid < 0 or jid >= model.njnt:
            raise ValueError(f"joints: no joint {j!r} in the model")
        if int(model.jnt_type[jid]) not in _HINGE_SLIDE:
            raise ValueError(f"joints: {model.joint(jid).name!r} is not a hinge or slide joint")
        dofs.append(int(model.jnt_dofadr[jid]))
        qadr.append(int(model.jnt_qposadr[jid]))
    return np.array(dofs, dtype=int), np.array(qadr, dtype=int)


def _dof_limits(model, dof_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    jids = model.dof_jntid[dof_ids]
    lo, hi = model.jnt_range[jids, 0].copy(), model.jnt_range[jids, 1].copy()
    unlimited = ~model.jnt_limited[jids].astype(bool)
    lo[unlimited], hi[unlimited] = -np.inf, np.inf
    return lo, hi


# ----------------------------------------------------------------------------- DLS


def dls_ik_step(
    model,
    data,
    site_or_body: str | int,
    target_pos: np.ndarray,
    target_rot: np.ndarray | None = None,
    dof_ids: Sequence[int] | None = None,
    damping: float = 1e-2,
    max_step: float = 0.2,
    rot_weight: float = 1.0,
    kind: str = "auto",
) -> np.ndarray:
    """One DLS step ``dq`` (one entry per dof in ``dof_ids``) moving a site/body towards a target.

    ``data`` must hold current kinematics (after ``mj_forward``, or ``mj_kinematics`` +
    ``mj_comPos``). ``target_rot`` (3x3, world) is optional; without it only position is
    tracked. ``dof_ids`` defaults to all dofs. The step's largest entry is at most
    ``max_step``.
    """
    kind, i = _resolve_frame(model, site_or_body, kind)
    dof_ids = np.arange(model.nv) if dof_ids is None else np.asarray(dof_ids, dtype=int)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    if kind == "site":
        mujoco.mj_jacSite(model, data, jacp, jacr, i)
    else:
        mujoco.mj_jacBody(model, data, jacp, jacr, i)
    pos, rot = _frame_pose(data, kind, i)
    err = [np.asarray(target_pos, dtype=np.float64) - pos]
    jac = [jacp[:, dof_ids]]
    if target_rot is not None:
        err.append(rot_weight * rotation_error(np.asarray(target_rot, dtype=np.float64), rot))
        jac.append(rot_weight * jacr[:, dof_ids])
    e, j = np.concatenate(err), np.concatenate(jac)
    dq = j.T @ np.linalg.solve(j @ j.T + damping**2 * np.eye(len(e)), e)
    biggest = np.abs(dq).max(initial=0.0)
    if biggest > max_step:
        dq *= max_step / biggest
    return dq


@dataclass
class IKResult:
    qpos: np.ndarray  # full model qpos with the solved joints
    q: np.ndarray  # the solved joints only, in the order given
    pos_error: float  # metres
    rot_error: float  # radians (0 when no target_rot)
    iterations: int
    converged: bool


def solve_ik(
    model,
    data,
    site_or_body: str | int,
    target_pos: np.ndarray,
    target_rot: np.ndarray | None = None,
    joints: Sequence[str | int] | None = None,
    max_iters: int = 100,
    tol_pos: float = 1e-4,
    tol_rot: float = 1e-3,
    damping: float = 1e-2,
    max_step: float = 0.2,
    rot_weight: float = 1.0,
    respect_limits: bool = True,
    kind: str = "auto",
    scratch=None,
) -> IKResult:
    """Iterate ``dls_ik_step`` on a copy of ``data.qpos`` (``data`` is not modified).

    ``joints`` (hinge/slide names or ids) are the ones IK may move (default: all hinge
    and slide joints). Each iteration runs ``mj_kinematics`` + ``mj_comPos`` on
    ``scratch`` (an ``MjData`` of the same model; one is made if not given), then clips
    the joints to their ranges when ``respect_limits``.
    """
    kind, i = _resolve_frame(model, site_or_body, kind)
    if joints is None:
        joints = [j for j in range(model.njnt) if int(model.jnt_type[j]) in _HINGE_SLIDE]
    dof_ids, qadr = joint_dofs(model, joints)
    lo, hi = _dof_limits(model, dof_ids)
    s = mujoco.MjData(model) if scratch is None else scratch
    s.qpos[:] = data.qpos
    s.mocap_pos[:] = data.mocap_pos
    s.mocap_quat[:] = data.mocap_quat
    target_pos = np.asarray(target_pos, dtype=np.float64)
    pos_err = rot_err = np.inf
    it = 0
    for it in range(max_iters + 1):
        mujoco.mj_kinematics(model, s)
        mujoco.mj_comPos(model, s)
        pos, rot = _frame_pose(s, kind, i)
        pos_err = float(np.linalg.norm(target_pos - pos))
        rot_err = (
            0.0 if target_rot is None else float(np.linalg.norm(rotation_error(target_rot, rot)))
        )
        if (pos_err < tol_pos and rot_err < tol_rot) or it == max_iters:
            break
        dq = dls_ik_step(
            model, s, i, target_pos, target_rot, dof_ids, damping, max_step, rot_weight, kind
        )
        q = s.qpos[qadr] + dq
        s.qpos[qadr] = np.clip(q, lo, hi) if respect_limits else q
    converged = pos_err < tol_pos and rot_err < tol_rot
    return IKResult(s.qpos.copy(), s.qpos[qadr].copy(), pos_err, rot_err, it, bool(converged))


def planar_two_link_ik(
    l1: float, l2: float, x: float, y: float, elbow_up: bool = False
) -> tuple[float, float]:
    """Analytic IK of a planar 2-link arm (reference for tests): joint angles putting the tip at (x, y).

    Both joints turn about +z, link 1 starts along +x. ``elbow_up=False`` gives the
    solution with a positive elbow angle. Unreachable points are clamped to the
    workspace boundary.
    """
    c2 = np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
    q2 = float(np.arccos(c2)) * (-1.0 if elbow_up else 1.0)
    q1 = float(np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2)))
    return q1, q2


# ----------------------------------------------------------------------------- EE action mode


def ee_delta_to_joint_targets(
    robot: ArmKinematics,
    model,
    data,
    side: str,
    dpos: np.ndarray,
    drot_axisangle: np.ndarray,
    frame: str = "base",
    rot_weight: float = 0.3,
    max_iters: int = 30,
    damping: float = 5e-2,
) -> np.ndarray:
    """Upper-body joint targets realising a relative end-effector motion of one arm.

    EE mode of the action interface (FLOMO / LaST: relative EE pose per arm + gripper).
    The new EE target is the *measured* palm pose moved by ``dpos`` (metres) and
    rotated by ``drot_axisangle`` (radians, applied on the left), both expressed in the
    robot's heading frame (``frame="base"``, invariant to where the robot walks) or the
    world (``frame="world"``). IK moves only the five joints of that arm, from the
    measured posture. The arm has 5 dof, so not every 6-D pose is reachable: IK first
    solves the full pose with the rotation error weighted by ``rot_weight``, then
    corrects the position alone from there (position has priority; the orientation is
    a least-squares compromise). Returns the full upper-body target vector (order
    ``robot.upper_body_joint_names``): the other entries keep their current targets.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if frame not in ("base", "world"):
        raise ValueError(f"frame must be 'base' or 'world', got {frame!r}")
    dpos = np.asarray(dpos, dtype=np.float64).reshape(3)
    drot = np.asarray(drot_axisangle, dtype=np.float64).reshape(3)
    pos, rot = robot.ee_pose(model, data, side)
    r_frame = robot.heading_rot(data) if frame == "base" else np.eye(3)
    target_pos = pos + r_frame @ dpos
    target_rot = axis_angle_to_mat(r_frame @ drot) @ rot
    joints = robot.arm_joint_names(side)
    site, scratch = robot.palm_site(side), robot.scratch_data(model)
    # 1) full pose, orientation down-weighted; 2) position only from there (position has
    # priority: the minimal-norm position correction keeps the orientation compromise).
    solve_ik(model, data, site, target_pos, target_rot, joints=joints, max_iters=max_iters,
             damping=damping, rot_weight=rot_weight, kind="site", scratch=scratch)  # fmt: skip
    res = solve_ik(model, scratch, site, target_pos, None, joints=joints, max_iters=max_iters,
                   damping=damping, kind="site", scratch=scratch)  # fmt: skip
    q = robot.upper_body_targets(data)
    names = robot.upper_body_joint_names
    for j, value in zip(joints, res.q):
        q[names.index(j)] = value
    return q
