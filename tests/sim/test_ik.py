"""Tests for damped least-squares IK and the EE action mode (wamlab.sim.ik)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim.ik import dls_ik_step, ee_delta_to_joint_targets, planar_two_link_ik, solve_ik  # noqa: E402
from wamlab.sim.transforms import axis_angle_to_mat, mat_to_quat, quat_to_mat, rotation_error  # noqa: E402

L1, L2 = 0.4, 0.3


def planar_arm(limited: bool = False) -> mujoco.MjModel:
    """Two hinge links in the x-y plane (axes +z), link 1 along +x; tip site at the end."""
    spec = mujoco.MjSpec()
    b1 = spec.worldbody.add_body(name="l1")
    j1 = b1.add_joint(name="j1", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    b1.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, L1, 0, 0], size=[0.02, 0, 0])
    b2 = b1.add_body(name="l2", pos=[L1, 0, 0])
    j2 = b2.add_joint(name="j2", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])
    b2.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, L2, 0, 0], size=[0.02, 0, 0])
    b2.add_site(name="tip", pos=[L2, 0, 0])
    if limited:
        for j, rng in ((j1, [-0.5, 0.5]), (j2, [0.0, 1.0])):
            j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            j.range = rng
    return spec.compile()


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0.0, np.pi - 1e-3) / np.linalg.norm(v)
        r = axis_angle_to_mat(v)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.allclose(rotation_error(r, np.eye(3)), v, atol=1e-9)
        assert np.allclose(quat_to_mat(mat_to_quat(r)), r, atol=1e-12)
    r0 = axis_angle_to_mat([0.3, -0.2, 0.1])
    assert np.allclose(rotation_error(r0, r0), 0.0, atol=1e-12)


def test_planar_two_link_matches_analytic():
    model = planar_arm()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    for _ in range(10):
        r = rng.uniform(0.15, 0.65)
        a = rng.uniform(-np.pi, np.pi)
        x, y = r * np.cos(a), r * np.sin(a)
        q_ref = np.array(planar_two_link_ik(L1, L2, x, y))
        data.qpos[:] = [
            q_ref[0] + 0.2,
            max(q_ref[1] - 0.3, 0.05),
        ]  # start on the same (elbow > 0) branch
        res = solve_ik(model, data, "tip", np.array([x, y, 0.0]), joints=["j1", "j2"], tol_pos=1e-7)
        assert res.converged and res.pos_error < 1e-6
        diff = (res.q - q_ref + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(diff).max() < 1e-4
    # the analytic reference itself: forward kinematics reproduces the target
    q1, q2 = planar_two_link_ik(L1, L2, 0.3, 0.4)
    tip = [L1 * np.cos(q1) + L2 * np.cos(q1 + q2), L1 * np.sin(q1) + L2 * np.sin(q1 + q2)]
    assert np.allclose(tip, [0.3, 0.4], atol=1e-12)


def test_dls_step_reduces_error_and_is_bounded():
    model = planar_arm()
    data = mujoco.MjData(model)
    data.qpos[:] = [0.3, 0.8]
    mujoco.mj_forward(model, data)
    target = np.array([0.2, 0.45, 0.0])
    e0 = np.linalg.norm(target - data.site("tip").xpos)
    dq = dls_ik_step(model, data, "tip", target, dof_ids=[0, 1], max_step=0.05)
    assert dq.shape == (2,) and np.abs(dq).max() <= 0.05 + 1e-12
    data.qpos[:] += dq
    mujoco.mj_forward(model, data)
    assert np.linalg.norm(target - data.site("tip").xpos) < e0
    with pytest.raises(ValueError, match="nope"):
        dls_ik_step(model, data, "nope", target)


def test_solve_ik_respects_joint_ranges():
    model = planar_arm(limited=True)
    data = mujoco.MjData(model)
    # A target that would need j1 = pi/2: out of range, the solution stays inside it.
    res = solve_ik(
        model, data, "tip", np.array([0.0, 0.7, 0.0]), joints=["j1", "j2"], max_iters=200
    )
    assert not res.converged
    assert -0.5 - 1e-9 <= res.q[0] <= 0.5 + 1e-9 and 0.0 - 1e-9 <= res.q[1] <= 1.0 + 1e-9
    assert np.all(data.qpos == 0.0)  # the caller's data is untouched


@pytest.fixture(scope="module")
def g1():
    from wamlab.sim.robot import G1Robot

    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1])
    robot = G1Robot()
    robot.attach(spec, [0.0, 0.0], 0.0)
    model = spec.compile()
    data = mujoco.MjData(model)
    robot.bind(model, data)
    robot.reset(model, data, [1.0, -0.5], np.pi / 2)
    return robot, model, data


def test_g1_arm_reaches_reachable_targets(g1):
    robot, model, data = g1
    rng = np.random.default_rng(2)
    scratch = mujoco.MjData(model)
    for side in ("left", "right"):
        joints = robot.arm_joint_names(side)
        qadr = np.array([model.joint(j).qposadr[0] for j in joints])
        lo, hi = model.jnt_range[[model.joint(j).id for j in joints]].T
        for _ in range(5):
            scratch.qpos[:] = data.qpos
            scratch.mocap_pos[:], scratch.mocap_quat[:] = data.mocap_pos, data.mocap_quat
            scratch.qpos[qadr] = rng.uniform(np.maximum(lo, -1.0), np.minimum(hi, 1.2))
            mujoco.mj_kinematics(model, scratch)
            site = robot.palm_site(side)
            target_pos = scratch.site(site).xpos.copy()
            target_rot = scratch.site(site).xmat.reshape(3, 3).copy()
            res = solve_ik(model, data, site, target_pos, target_rot, joints=joints, max_iters=200)
            assert res.pos_error < 5e-3, (side, res)
            assert np.all(res.q >= lo - 1e-9) and np.all(res.q <= hi + 1e-9)


def test_ee_delta_moves_the_palm_in_the_heading_frame(g1):
    robot, model, data = g1
    before = robot.upper_body_targets(data)
    p0, _ = robot.ee_pose(model, data, "left")
    dpos = np.array([0.04, 0.0, 0.03])
    q = ee_delta_to_joint_targets(robot, model, data, "left", dpos, np.zeros(3))
    assert q.shape == (11,)
    names = robot.upper_body_joint_names
    right = [names.index(j) for j in robot.arm_joint_names("right")]
    assert np.allclose(q[right], before[right]) and q[0] == before[0]  # only the left arm moves
    scratch = mujoco.MjData(model)
    scratch.qpos[:] = data.qpos
    scratch.mocap_pos[:], scratch.mocap_quat[:] = data.mocap_pos, data.mocap_quat
    scratch.qpos[robot.upper_qadr] = q
    mujoco.mj_kinematics(model, scratch)
    moved = scratch.site(robot.palm_site("left")).xpos - p0
    expected = robot.heading_rot(data) @ dpos  # robot faces +y: forward is world +y
    assert np.linalg.norm(moved - expected) < 5e-3
    with pytest.raises(ValueError, match="side"):
        ee_delta_to_joint_targets(robot, model, data, "middle", dpos, np.zeros(3))
