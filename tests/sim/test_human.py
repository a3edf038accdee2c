"""Tests of the kinematic human embodiment (wamlab.sim.human)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from wamlab.sim import scene
from wamlab.sim.human import HumanBody

STAND = scene.STAND_POSES["table_a"]


@pytest.fixture()
def human_world():
    human = HumanBody()
    model, data, handles = scene.compile_world(
        embodiment=human, robot_pos=STAND[:2], robot_yaw=STAND[2]
    )
    return human, model, data, handles


def _foot_bottoms(model, data) -> np.ndarray:
    """Lowest z of every human foot / toe geom (capsules and spheres)."""
    out = []
    for g in range(model.ngeom):
        name = model.geom(g).name
        if not (name.startswith("human/") and ("foot" in name or "toes" in name)):
            continue
        z = data.geom_xpos[g, 2] - model.geom_size[g, 0]
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z -= model.geom_size[g, 1] * abs(data.geom_xmat[g].reshape(3, 3)[2, 2])
        out.append(z)
    return np.array(out)


def test_is_kinematic_and_stands_on_the_floor(human_world):
    human, model, data, _ = human_world
    assert model.nu == 0  # no actuators, no robot actions
    for g in range(model.ngeom):
        if model.geom(g).name.startswith("human/"):
            assert model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
    kp = human.keypoints(model, data)
    assert np.abs(kp.feet[:, 2]).max() < 0.02
    assert np.abs(_foot_bottoms(model, data)).max() < 0.02
    assert 1.45 < kp.head_pos[2] < 1.65  # a ~1.6 m person, eyes ~10 cm below the top
    q = data.qpos.copy()
    for _ in range(300):  # physics steps of the shared world leave the human where it is
        mujoco.mj_step(model, data)
    human_q = [
        model.jnt_qposadr[j] for j in range(model.njnt) if model.joint(j).name.startswith("human/")
    ]
    assert np.abs(data.qpos[human_q] - q[human_q]).max() < 1e-9


def test_walks_forward_one_metre_with_alternating_feet(human_world):
    human, model, data, _ = human_world
    start = human.keypoints(model, data).feet.mean(axis=0)
    dt, lifted = 0.02, []
    for k in range(150):  # 0.5 m/s for 2 s, then stop
        cmd = np.array([0.5, 0.0, 0.0]) if k < 100 else np.zeros(3)
        human.locomote(model, data, cmd, dt)
        feet = human.keypoints(model, data).feet
        lifted.append(feet[:, 2] > 0.02)
    end = human.keypoints(model, data).feet
    assert human.pose[0] - STAND[0] == pytest.approx(1.0, abs=1e-6)
    assert end.mean(axis=0)[0] - start[0] == pytest.approx(1.0, abs=0.05)
    assert np.abs(end[:, 2]).max() < 0.02 and np.abs(end[:, 1]).max() < 0.15
    lifted = np.array(lifted)
    assert not (lifted[:, 0] & lifted[:, 1]).any()  # never both feet in the air
    swings = [int(np.argmax(row)) for row in lifted if row.any()]
    order = [s for i, s in enumerate(swings) if i == 0 or s != swings[i - 1]]
    assert len(order) >= 5 and all(a != b for a, b in zip(order, order[1:]))


def test_hands_reach_table_targets(human_world):
    human, model, data, _ = human_world
    table = data.site_xpos[scene.region_site_id(model, "table_a")]
    top = scene.TABLE_HEIGHT
    for targets in (
        [[1.03, 0.10, top + 0.08], [1.03, -0.10, top + 0.08]],
        [[0.98, 0.35, top + 0.05], [1.12, -0.30, top + 0.12]],
        [[1.10, 0.0, top + 0.10], [np.nan] * 3],
    ):
        human.set_hand_targets(model, data, np.array(targets))
        err = human.hand_error(model, data)
        assert np.nanmax(err) < 0.02, (targets, err)
        assert scene.point_in_region(model, data, np.array(targets)[0], "table_a")
    assert table[2] > top
    human.set_hand_targets(model, data, None)
    assert np.isnan(human.hand_error(model, data)).all()
    with pytest.raises(ValueError, match="shape"):
        human.set_hand_targets(model, data, np.zeros(3))


def test_keypoints_match_head_camera_and_render(human_world):
    human, model, data, _ = human_world
    human.set_hand_targets(model, data, np.array([[1.05, 0.1, 0.8], [1.05, -0.1, 0.8]]))
    kp = human.keypoints(model, data)
    cam = model.camera(human.cameras["head"]).id
    cam_rot = data.cam_xmat[cam].reshape(3, 3)  # columns: right, up, backwards
    assert np.allclose(kp.head_pos, data.cam_xpos[cam], atol=1e-6)
    assert np.allclose(kp.head_rot[:, 0], -cam_rot[:, 2], atol=1e-6)  # x forward = view direction
    assert np.allclose(kp.head_rot[:, 2], cam_rot[:, 1], atol=1e-6)  # z up = image up
    assert np.allclose(kp.head_rot.T @ kp.head_rot, np.eye(3), atol=1e-9)
    assert abs(kp.head_rot[2, 1]) < 0.15  # no head roll: the left axis stays horizontal
    gaze = np.array([1.05, 0.0, 0.8]) - kp.head_pos
    assert kp.head_rot[:, 0] @ gaze / np.linalg.norm(gaze) > 0.95
    renderer = mujoco.Renderer(model, 64, 64)
    for name in human.cameras.values():
        renderer.update_scene(data, name)
        img = renderer.render()
        assert img.std() > 5.0, name
    renderer.close()


def test_carry_and_release_an_object(human_world):
    human, model, data, h = human_world
    apple = data.xpos[h.objects["apple"]].copy()
    human.set_hand_targets(
        model, data, np.array([apple + [0, 0, 0.06], [np.nan] * 3]), palm_normals=None
    )
    human.set_hand_closure(model, data, [1.0, 0.0])
    assert human.attach_object(model, data, "apple") == "left"
    lift = apple + [-0.1, 0.05, 0.25]
    human.set_hand_targets(model, data, np.array([lift, [np.nan] * 3]))
    for _ in range(50):
        human.locomote(model, data, np.zeros(3), 0.02)
        for _ in range(10):
            mujoco.mj_step(model, data)
    assert np.linalg.norm(data.xpos[h.objects["apple"]] - (apple + [-0.1, 0.05, 0.19])) < 0.03
    assert human.release_object(model, data) == "apple"
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert data.xpos[h.objects["apple"]][2] < scene.TABLE_HEIGHT + 0.05  # fell back onto the table
    with pytest.raises(KeyError, match="pear"):
        human.attach_object(model, data, "pear")
