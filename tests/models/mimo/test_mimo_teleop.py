"""MIMO teleoperation safety criterion (Eq. 1) and the scripted master driving the sim."""

import numpy as np
import pytest

from wamlab.models.mimo.teleop import (
    ScriptedMaster,
    TeleopDriver,
    TeleopReading,
    overload,
    root_weights,
)


def test_eq1_by_hand():
    w = [0.5, 0.3, 0.2]
    assert overload([1.0, 2.0, 3.0], [0.5, 2.5, 2.0], w) == pytest.approx(0.5 * 0.5 + 0.3 * 0.5 + 0.2 * 1.0)
    assert overload([1.0, 2.0, 3.0], [1.0, 2.0, 3.0], w) == 0.0
    with pytest.raises(ValueError, match="shapes"):
        overload([1.0], [1.0, 2.0], [1.0])


def test_root_joints_weigh_more():
    w = root_weights()
    assert w.shape == (11,) and w.sum() == pytest.approx(1.0)
    left = w[1:6]
    assert (np.diff(left) < 0).all() and np.array_equal(left, w[6:11]) and w[0] >= left[0]


def test_lock_engages_holds_and_releases_without_sim():
    d = TeleopDriver(tau_total=0.1, weights=np.ones(11) / 11)
    slave = np.zeros(11)
    far = np.full(11, 0.5)
    a = d.action(TeleopReading(np.full(11, 0.05)), slave)  # small deviation: transmitted as is
    assert not d.locked and np.allclose(a[:11], 0.05)
    a = d.action(TeleopReading(far), slave)  # 0.5 > 0.1: lock, the exoskeleton holds where it is
    assert d.locked and np.allclose(a[:11], far)
    a = d.action(TeleopReading(far + 0.3), slave)  # the operator pushes on: nothing more is sent
    assert d.locked and np.allclose(a[:11], far)
    a = d.action(TeleopReading(far), far - 0.01)  # slave caught up, operator back at the held pose
    assert not d.locked
    a = d.action(TeleopReading(far, trigger=np.array([1.0, 0.2]), joystick=np.array([0.3, 0, 0.1]), grip=False), far)
    assert np.allclose(a[11:13], [1.0, 0.2]) and np.allclose(a[13:], 0.0)  # grip off: base does not move


def test_scripted_master_interpolates():
    m = ScriptedMaster([(0, np.zeros(11)), (10, np.ones(11))], joystick=[(5, [0.2, 0.0, 0.0])], grip_off=[(8, 9)])
    assert np.allclose(m(5).joints, 0.5) and np.allclose(m(20).joints, 1.0)
    assert m(4).joystick[0] == 0 and m(6).joystick[0] == 0.2 and not m(8).grip and m(9).grip


@pytest.fixture(scope="module")
def env():
    from wamlab.sim.env import WamEnv

    e = WamEnv("BoxStowing", cameras=(), action_mode="joint")
    yield e
    e.close()


def _start(env):
    obs, _ = env.reset(seed=0)
    return np.asarray(obs["state"][:11], np.float64)


def test_slow_master_drives_the_arm_without_locking(env):
    q0 = _start(env)
    q1 = q0.copy()
    q1[1] -= 0.6  # left shoulder pitch
    d = TeleopDriver(tau_total=0.03)
    out = d.run(env, ScriptedMaster([(0, q0), (60, q1)]), 70)
    assert not any(o["locked"] for o in out)
    assert out[-1]["slave"][1] - q0[1] < -0.4  # the robot's arm followed the master


def test_fast_master_overloads_and_the_lock_freezes_the_command(env):
    q0 = _start(env)
    q1 = q0.copy()
    q1[1] -= 0.8
    d = TeleopDriver(tau_total=0.03)
    out = d.run(env, ScriptedMaster([(0, q0), (3, q1)]), 40)
    first = next(i for i, o in enumerate(out) if o["locked"])
    assert out[first]["delta_theta"] > 0.03 and first <= 2
    held = out[first]["command"]
    assert all(np.allclose(o["command"], held) for o in out[first:] if o["locked"])
    assert abs(out[-1]["slave"][1] - held[1]) < 0.05  # the slave settles on the held pose, not the master's
    assert abs(out[-1]["slave"][1] - q1[1]) > 0.3
