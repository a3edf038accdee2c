"""Tests for the whole-body-controller abstraction (wamlab.sim.wbc) and the G1 leg animation."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim.wbc import GaitGenerator, GaitParams, HeadingIntegrator, wrap_angle  # noqa: E402

# ----------------------------------------------------------------------------- heading


def test_heading_straight_line_and_limits():
    h = HeadingIntegrator(max_vx=0.6, max_vy=0.3, max_yaw_rate=1.0)
    h.reset(1.0, 2.0, np.pi / 2)
    for _ in range(100):
        h.step([0.3, 0.0, 0.0], 0.02)
    assert np.allclose(h.pose, [1.0, 2.6, np.pi / 2], atol=1e-12)  # forward = world +y
    assert np.allclose(h.clip([5.0, -5.0, 9.0]), [0.6, -0.3, 1.0])
    h.step([5.0, 0.0, 0.0], 1.0)
    assert np.allclose(h.velocity, [0.6, 0.0, 0.0])
    with pytest.raises(ValueError, match="command"):
        h.step([1.0, 2.0], 0.1)


def test_heading_exact_for_constant_command():
    cmd = np.array([0.4, 0.1, 0.7])
    one = HeadingIntegrator.integrate(np.array([0.5, -0.2, 0.3]), cmd, 2.0)
    many = np.array([0.5, -0.2, 0.3])
    for _ in range(2000):
        many = HeadingIntegrator.integrate(many, cmd, 0.001)
    assert np.allclose(one, many, atol=1e-9)
    # closed form: a circle of radius |v| / w around the turning centre
    w = cmd[2]
    start = np.array([0.5, -0.2])
    centre = (
        start
        + np.array([-cmd[1], cmd[0]])
        @ np.array([[np.cos(0.3), np.sin(0.3)], [-np.sin(0.3), np.cos(0.3)]])
        / w
    )
    assert np.isclose(np.linalg.norm(one[:2] - centre), np.linalg.norm(cmd[:2]) / w)
    assert np.isclose(one[2], wrap_angle(0.3 + 1.4))
    # tiny yaw rates are continuous with the straight line
    a = HeadingIntegrator.integrate(np.zeros(3), [0.3, 0.0, 1e-9], 1.0)
    assert np.allclose(a, [0.3, 0.0, 1e-9], atol=1e-9)


# ----------------------------------------------------------------------------- gait


def walk(gait: GaitGenerator, cmd, seconds: float, dt: float = 0.02, pose=None):
    h = HeadingIntegrator()
    h.pose = np.zeros(3) if pose is None else np.asarray(pose, float)
    states = []
    for _ in range(int(round(seconds / dt))):
        pose = h.step(cmd, dt)
        states.append(gait.step(pose, h.velocity, dt))
    return h, states


def test_gait_stands_still_at_zero_command():
    gait = GaitGenerator()
    start = gait.reset(np.zeros(3))
    _, states = walk(gait, [0.0, 0.0, 0.0], 1.0)
    assert all(s.contact.all() and s.phase == start.phase for s in states)
    assert np.allclose(states[-1].feet_pos, start.feet_pos)


def test_gait_phase_rate_proportional_to_speed_and_turning():
    p = GaitParams(step_length=0.25, min_frequency=0.1, max_frequency=3.0, turn_radius=0.3)
    gait = GaitGenerator(p)
    assert np.isclose(gait.rate_for([0.2, 0.0, 0.0]), 0.8)
    assert np.isclose(gait.rate_for([0.4, 0.0, 0.0]), 1.6)
    assert np.isclose(gait.rate_for([0.0, 0.0, 0.5]), 0.6)  # turning advances the phase too
    assert np.isclose(gait.rate_for([0.0, 0.3, 0.0]), gait.rate_for([0.3, 0.0, 0.0]))
    assert gait.rate_for([0.0, 0.0, 0.0]) == 0.0


def test_gait_stance_feet_fixed_swing_arc_and_stride():
    p = GaitParams()
    gait = GaitGenerator(p)
    gait.reset(np.zeros(3))
    h, states = walk(gait, [0.3, 0.0, 0.0], 3.0)
    heights = np.array([s.feet_pos[:, 2] for s in states])
    assert heights.max() == pytest.approx(p.foot_height + p.step_height, abs=2e-3)
    for a, b in zip(states, states[1:]):
        for leg in (0, 1):
            if a.contact[leg] and b.contact[leg]:
                assert np.allclose(a.feet_pos[leg], b.feet_pos[leg])  # stance feet never slide
            if b.contact[leg]:
                assert b.feet_pos[leg, 2] == pytest.approx(p.foot_height)
    # feet keep up with the body: each foot stays within reach of its nominal spot
    nominal, _ = gait.nominal_feet(h.pose)
    assert np.abs(states[-1].feet_pos[:, :2] - nominal[:, :2]).max() < p.max_foot_offset


def test_gait_settles_with_both_feet_down_after_stopping():
    gait = GaitGenerator()
    gait.reset(np.zeros(3))
    h, _ = walk(gait, [0.3, 0.1, 0.4], 1.3)
    _, states = walk(gait, [0.0, 0.0, 0.0], 3.0, pose=h.pose)
    last = states[-1]
    assert last.contact.all() and gait.rate == 0.0
    nominal, yaw = gait.nominal_feet(h.pose)
    assert np.abs(last.feet_pos - nominal).max() < 1e-6
    assert np.abs(wrap_angle(last.feet_yaw - yaw)).max() < 1e-6


def test_gait_is_deterministic():
    a, b = GaitGenerator(), GaitGenerator()
    _, sa = walk(a, [0.25, -0.05, 0.3], 1.5)
    _, sb = walk(b, [0.25, -0.05, 0.3], 1.5)
    assert all(
        np.array_equal(x.feet_pos, y.feet_pos) and x.phase == y.phase for x, y in zip(sa, sb)
    )


# ----------------------------------------------------------------------------- G1 legs


@pytest.fixture(scope="module")
def g1():
    from wamlab.sim.robot import G1Robot

    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    robot = G1Robot()
    robot.attach(spec, [0.0, 0.0], 0.0)
    model = spec.compile()
    data = mujoco.MjData(model)
    robot.bind(model, data)
    return robot, model, data


@pytest.mark.parametrize(
    "cmd", [[0.3, 0.0, 0.0], [0.0, 0.15, 0.0], [0.1, 0.0, 0.6], [-0.2, 0.0, 0.0]]
)
def test_g1_feet_follow_the_gait_without_slip(g1, cmd):
    robot, model, data = g1
    robot.reset(model, data, [0.0, 0.0], 0.3)
    dt = 0.02
    sites = [robot.foot_sites[s] for s in ("left", "right")]
    prev = prev_contact = None
    worst_err = worst_slip = 0.0
    for _ in range(int(2.0 / dt)):
        robot.locomote(model, data, np.array(cmd), dt)
        mujoco.mj_kinematics(model, data)
        st = robot.gait_state
        feet = data.site_xpos[sites].copy()
        worst_err = max(worst_err, np.abs(feet - st.feet_pos).max())
        if prev is not None:
            for leg in (0, 1):
                if st.contact[leg] and prev_contact[leg]:
                    worst_slip = max(worst_slip, np.linalg.norm(feet[leg] - prev[leg]))
        prev, prev_contact = feet, st.contact.copy()
    assert worst_err < 0.02  # measured: < 1e-4 m (IK converges to 1e-5)
    assert worst_slip < 0.01
    # soles on the floor while standing, feet below the hips
    robot.locomote(model, data, np.zeros(3), 3.0)
    mujoco.mj_kinematics(model, data)
    soles = data.site_xpos[[robot.sole_sites[s] for s in ("left", "right")]]
    assert np.abs(soles[:, 2]).max() < 1e-3
