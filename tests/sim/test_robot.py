"""Tests for the Unitree G1 embodiment (wamlab.sim.robot) and its assets (wamlab.sim.assets)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim import assets  # noqa: E402
from wamlab.sim.embodiment import EMBODIMENT_ROBOT, Keypoints  # noqa: E402
from wamlab.sim.robot import G1Robot  # noqa: E402

ROBOT_NQ, ROBOT_NU = 37, 25  # 12 legs + torso + 10 arms + 14 fingers; legs unactuated
BOX = 0.025  # half size


def make_world(box_pos) -> mujoco.MjSpec:
    """Floor, a 0.75 m table in front of the origin and a small free box."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1])
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], rgba=[0.6, 0.6, 0.5, 1]
    )
    table = spec.worldbody.add_body(name="table", pos=[0.65, 0, 0.375])
    table.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.25, 0.5, 0.375], rgba=[0.5, 0.35, 0.2, 1]
    )
    box = spec.worldbody.add_body(name="box", pos=list(box_pos))
    box.add_freejoint(name="box/free")
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[BOX] * 3, rgba=[0.9, 0.1, 0.1, 1], mass=0.1)
    return spec


@pytest.fixture()
def world():
    """Robot at the origin facing +x with the box held out in its left hand's grasp centre."""
    robot = G1Robot()
    spec = make_world([0.363, 0.088, 0.831])  # the left palm centre in the home posture
    robot.attach(spec, [0.0, 0.0], 0.0)
    robot.register_graspables(spec, ["box"])
    model = spec.compile()
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    data = mujoco.MjData(model)
    robot.bind(model, data)
    robot.reset(model, data, [0.0, 0.0], 0.0)
    return robot, model, data


def step(model, data, seconds: float):
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)


# ----------------------------------------------------------------------------- assets


def test_assets_are_found_without_import():
    import sys

    paths = assets.g1_assets()
    assert paths.robot_xml.name == "robot.xml" and paths.left_gripper_xml.is_file()
    assert "robosuite_models" not in sys.modules and "robosuite" not in sys.modules
    with pytest.raises(ModuleNotFoundError, match="no_such_pkg_wamlab"):
        assets.package_root("no_such_pkg_wamlab")


def test_decimation_is_cached_and_atomic(tmp_path):
    src = assets.g1_assets().robot_xml.parent / "meshes" / "torso_link.STL"
    out = assets.decimate_mesh(src, 800, cache=tmp_path)
    verts, faces = assets.read_stl(out)
    assert 600 <= len(faces) <= 800 * 1.1
    assert len(faces) < len(assets.read_stl(src)[1]) / 20
    mtime = out.stat().st_mtime_ns
    assert (
        assets.decimate_mesh(src, 800, cache=tmp_path) == out and out.stat().st_mtime_ns == mtime
    )  # reused
    assert assets.decimate_mesh(src, 900, cache=tmp_path) != out  # target is part of the key
    assert not list((tmp_path / "meshes").glob("*.tmp"))
    # the shape survives: nothing sticks out of the original's bounding box (3 mm slack),
    # and the box shrinks by at most 1.5 cm per side
    v0 = assets.read_stl(src)[0]
    assert np.all(verts.min(0) > v0.min(0) - 3e-3) and np.all(verts.max(0) < v0.max(0) + 3e-3)
    assert np.all(verts.min(0) < v0.min(0) + 0.015) and np.all(verts.max(0) > v0.max(0) - 0.015)


# ----------------------------------------------------------------------------- model


def test_model_sizes_names_and_collisions(world):
    robot, model, data = world
    assert robot.name == EMBODIMENT_ROBOT
    assert model.nq == ROBOT_NQ + 7 and model.nu == ROBOT_NU and model.nmocap == 1
    assert model.nmeshface < 80_000  # decimated (the wheel's meshes have 343k faces)
    assert robot.action_dims["joint"] == 16 and robot.action_dims["ee"] == 17
    assert len(robot.upper_body_joint_names) == 11
    for side in ("left", "right"):
        for j in robot.leg_joint_names(side):
            assert (
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, j) == -1
            )  # legs are kinematic
    torso = model.body("g1/torso_link").id
    leg = model.body("g1/l_knee_link").id
    palm = model.body("g1/lg_left_hand").id
    colliding = {
        int(model.geom_bodyid[g])
        for g in range(model.ngeom)
        if model.geom_contype[g] or model.geom_conaffinity[g]
    }
    assert torso not in colliding and leg not in colliding and palm in colliding
    assert model.body("g1/l_elbow_pitch_link").id in colliding
    # at rest nothing of the robot touches anything
    step(model, data, 0.05)
    robot_bodies = {b for b in range(model.nbody) if model.body(b).name.startswith("g1/")}
    touching = [c for c in data.contact[: data.ncon] if model.geom_bodyid[c.geom1] in robot_bodies]
    assert all(model.body(model.geom_bodyid[c.geom2]).name == "box" for c in touching)


def test_cameras_render(world):
    robot, model, data = world
    assert set(robot.cameras) == {"head", "wrist_left", "wrist_right"}
    with mujoco.Renderer(model, 64, 64) as renderer:
        for name in robot.cameras.values():
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name) >= 0
            renderer.update_scene(data, camera=name)
            img = renderer.render()
            assert img.shape == (64, 64, 3) and img.std() > 5.0
    # the head camera sits at the front of the head and looks down
    cam = model.camera("g1/head").id
    forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
    assert forward[0] > 0.5 and forward[2] < -0.5
    assert data.cam_xpos[cam][2] > 1.1


def test_locomote_moves_the_pelvis_by_the_integrated_command(world):
    robot, model, data = world
    p0 = data.body("g1/pelvis").xpos.copy()
    dt = 0.05
    for _ in range(int(2.0 / dt)):
        robot.locomote(model, data, np.array([0.3, 0.0, 0.0]), dt)
        step(model, data, dt)
    moved = data.body("g1/pelvis").xpos - p0
    assert (
        moved[0] == pytest.approx(0.6, abs=1e-6) and abs(moved[1]) < 1e-9 and abs(moved[2]) < 1e-9
    )
    prop = robot.proprioception(model, data)
    assert np.allclose(prop["base_lin_vel"], [0.3, 0.0, 0.0]) and np.allclose(
        prop["gravity"], [0, 0, -1]
    )
    # turning in place changes the heading, not the position
    for _ in range(20):
        robot.locomote(model, data, np.array([0.0, 0.0, 0.5]), dt)
    mujoco.mj_kinematics(model, data)
    assert data.body("g1/pelvis").xpos[0] == pytest.approx(p0[0] + 0.6, abs=1e-9)
    assert np.allclose(robot.heading_rot(data)[:, 0], [np.cos(0.5), np.sin(0.5), 0.0])


def test_hands_close_and_open(world):
    robot, model, data = world
    data.qpos[model.joint("box/free").qposadr[0] + 2] = 2.0  # box away from the hand
    fingers = robot.finger_qadr["right"]
    robot.set_hands(data, [1.0, 1.0])
    step(model, data, 0.6)
    assert robot.hand_closure(data)[1] > 0.8
    assert np.abs(data.qpos[fingers]).max() > 0.8
    robot.set_hands(data, [0.0, 0.0])
    step(model, data, 0.6)
    assert robot.hand_closure(data).max() < 0.1


def test_grasp_assist_lifts_and_releases_the_box(world):
    robot, model, data = world
    robot.set_hands(data, [1.0, 0.0])
    assert robot.grasp.grasped() == {"left": "box", "right": None}
    step(model, data, 0.5)
    z0 = data.body("box").xpos[2]
    q = robot.upper_body_targets(data)
    q[robot.upper_body_joint_names.index("g1/l_shoulder_pitch_joint")] = -0.9  # raise the arm
    robot.set_upper_body_targets(data, q)
    step(model, data, 1.0)
    palm, _ = robot.ee_pose(model, data, "left")
    assert data.body("box").xpos[2] > z0 + 0.15
    assert np.linalg.norm(data.body("box").xpos - palm) < 0.03
    assert robot.proprioception(model, data)["grasping"].tolist() == [1.0, 0.0]
    robot.set_hands(data, [0.0, 0.0])
    assert robot.grasp.grasped()["left"] is None
    step(model, data, 1.0)
    assert data.body("box").xpos[2] < 0.8  # fell back onto the table


def test_no_grasp_when_the_object_is_out_of_reach(world):
    robot, model, data = world
    adr = model.joint("box/free").qposadr[0]
    data.qpos[adr : adr + 3] = [0.55, -0.3, 0.775]  # on the table, far from both hands
    mujoco.mj_forward(model, data)
    robot.set_hands(data, [1.0, 1.0])
    assert robot.grasp.grasped() == {"left": None, "right": None}


def test_keypoints_proprioception_and_actions(world):
    robot, model, data = world
    kp = robot.keypoints(model, data)
    assert isinstance(kp, Keypoints) and kp.hands.shape == (2, 3) and kp.feet.shape == (2, 3)
    assert kp.head_pos[2] > 1.1 and np.allclose(kp.head_rot, np.eye(3), atol=1e-6)
    assert (
        np.abs(kp.feet[:, 2]).max() < 1e-3 and kp.feet[0, 1] > 0 > kp.feet[1, 1]
    )  # left foot on the left
    assert kp.hands[0, 0] > 0.2  # hands in front
    prop = robot.proprioception(model, data)
    assert prop["joint_pos"].shape == (11,) and prop["hand_joint_pos"].shape == (14,)
    assert robot.proprioception_vector(model, data).shape == (35,)
    joint_action = np.concatenate([robot.upper_body_targets(data), [0.0, 0.0], [0.2, 0.0, 0.1]])
    robot.apply_action(model, data, joint_action, 0.05, mode="joint")
    ee_action = np.zeros(17)
    ee_action[2] = 0.02  # left palm up 2 cm
    robot.apply_action(model, data, ee_action, 0.05, mode="ee")
    with pytest.raises(ValueError, match="16"):
        robot.apply_action(model, data, np.zeros(5), 0.05)
    with pytest.raises(ValueError, match="11"):
        robot.set_upper_body_targets(data, np.zeros(3))


def test_attach_with_pose_and_errors():
    robot = G1Robot(prefix="bot/")
    spec = make_world([0.5, 0.0, 0.775])
    robot.attach(spec, [1.0, -2.0, 0.0], np.pi)
    with pytest.raises(ValueError, match="nothere"):
        robot.register_graspables(spec, ["nothere"])
    with pytest.raises(RuntimeError, match="already attached"):
        robot.attach(spec, [0.0, 0.0], 0.0)
    model = spec.compile()
    data = mujoco.MjData(model)
    with pytest.raises(RuntimeError, match="bind"):
        robot.locomote(model, data, np.zeros(3), 0.1)
    robot.bind(model, data)
    robot.reset(model, data, [1.0, -2.0], np.pi)
    assert robot.cameras["head"] == "bot/head"
    assert np.allclose(data.body("bot/pelvis").xpos, [1.0, -2.0, robot.cfg.pelvis_height])
    assert data.body("bot/lg_left_hand").xpos[0] < 1.0  # facing -x: hands at smaller x
