"""Tests of the kitchen world (wamlab.sim.scene)."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from wamlab.sim import scene
from wamlab.sim.embodiment import Embodiment, Keypoints

EXPECTED_REGIONS = {
    "table_a", "table_b", "cart", "sink", "trash", "bin_white", "bin_black", "cabinet", "mark",
    "bowl", "storage_bin", "tote", "doorway",
    *(f"stand_{f}" for f in scene.STAND_POSES),
}  # fmt: skip


@pytest.fixture(scope="module")
def world():
    return scene.compile_world()


class BoxBot(Embodiment):
    """Minimal embodiment test double: a mocap box with a head camera."""

    name = "robot"
    prefix = "boxbot/"

    def __init__(self):
        self.graspables = None

    def attach(self, world, pos, yaw):
        body = world.worldbody.add_body(name="boxbot/base", mocap=True, pos=[pos[0], pos[1], 0.5])
        body.add_geom(name="boxbot/geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.5],
                      contype=0, conaffinity=0)  # fmt: skip
        body.add_camera(name="boxbot/head", pos=[0.1, 0, 0.4], xyaxes=[0, -1, 0, 0, 0, 1])

    def register_graspables(self, spec, body_names):
        self.graspables = list(body_names)

    def bind(self, model, data):
        self.mocap = model.body_mocapid[model.body("boxbot/base").id]

    def reset(self, model, data, pos, yaw):
        data.mocap_pos[self.mocap] = [pos[0], pos[1], 0.5]

    def locomote(self, model, data, command, dt):
        data.mocap_pos[self.mocap, :2] += np.asarray(command[:2]) * dt

    def keypoints(self, model, data):
        p = data.mocap_pos[self.mocap]
        return Keypoints(p + [0, 0, 0.4], np.eye(3), np.stack([p, p]), np.stack([p, p]))

    @property
    def cameras(self):
        return {"head": "boxbot/head"}


def test_world_compiles_and_names_exist(world):
    model, data, h = world
    assert set(scene.region_names(model)) == EXPECTED_REGIONS
    assert set(h.regions) == EXPECTED_REGIONS
    for name in scene.DEFAULT_OBJECTS:
        assert name in h.objects, name
        assert model.joint(f"{name}/free").type == mujoco.mjtJoint.mjJNT_FREE
    for name in scene.ALL_FIXTURES:
        assert model.body(name).id == h.fixtures[name]
    assert model.joint("cabinet/hinge").type == mujoco.mjtJoint.mjJNT_HINGE
    for site in (
        "grasp/cabinet_handle",
        "grasp/tote_left",
        "grasp/tote_right",
        "grasp/storage_bin",
    ):
        model.site(site)
    assert set(h.lights) == {"light/main", "light/table", "light/fill"}
    assert set(h.cameras) == {"cam/overview", "cam/table_a_front"}
    assert model.nq == 7 * len(scene.DEFAULT_OBJECTS) + 1  # free objects + the door hinge
    assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0
    # every default object starts on its support region (or inside its container)
    for name in scene.DEFAULT_OBJECTS:
        support = scene.DEFAULT_PLACEMENT[name][0]
        region = support if support != "cabinet_top" else "cabinet"
        assert scene.object_in_region(model, data, name, region), (name, region)


def test_world_with_embodiment_and_graspables():
    bot = BoxBot()
    model, data, h = scene.compile_world(embodiment=bot, robot_pos=(0.2, -0.3), robot_yaw=0.0)
    assert np.allclose(data.mocap_pos[bot.mocap], [0.2, -0.3, 0.5])
    assert set(scene.DEFAULT_OBJECTS) <= set(bot.graspables)
    model.camera("boxbot/head")


def test_config_subset_ood_and_errors():
    cfg = scene.SceneConfig(
        fixtures=("table_a", "counter", "trash_bin"), objects=("apple", "banana", "highlighter")
    )
    model, data, h = scene.compile_world(cfg)
    assert set(h.objects) == {"apple", "banana", "highlighter"}
    assert h.door_joint == -1 and "cabinet" not in h.fixtures
    with pytest.raises(ValueError, match="pear"):
        scene.SceneConfig(objects=("pear",)).validate()
    with pytest.raises(ValueError, match="fridge"):
        scene.SceneConfig(fixtures=("fridge",)).validate()
    with pytest.raises(ValueError, match="cart"):  # white_box_2 sits on the cart
        scene.SceneConfig(fixtures=("table_a",), objects=("white_box_2",)).validate()
    with pytest.raises(KeyError, match="pool"):
        scene.object_in_region(model, data, "apple", "region/pool")
    with pytest.raises(KeyError, match="pear"):
        scene.object_in_region(model, data, "pear", "sink")


def test_cabinet_hinge_moves_and_door_angle_reads_it():
    model, data, h = scene.compile_world(scene.SceneConfig(door_angle=1.2))
    assert scene.door_angle(model, data) == pytest.approx(1.2)
    assert not scene.door_closed(model, data)
    dof = model.jnt_dofadr[h.door_joint]
    data.qfrc_applied[dof] = -3.0  # push it shut (N m about the hinge)
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert scene.door_closed(model, data)
    assert scene.door_angle(model, data) >= -1e-2  # the joint limit stops it at 0
    data.qfrc_applied[dof] = 2.0  # and pull it open again
    for _ in range(int(0.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert scene.door_angle(model, data) > 0.3
    scene.set_door_angle(model, data, 0.5)
    assert scene.door_angle(model, data) == pytest.approx(0.5)


def test_drop_into_trash_bin():
    model, data, h = scene.compile_world()
    assert scene.object_in_region(model, data, "apple", "table_a")
    assert not scene.object_in_region(model, data, "apple", "trash")
    above = data.site_xpos[h.regions["trash"]] + [0.03, -0.02, 0.45]
    scene.place_object(model, data, "apple", above)
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert scene.object_in_region(model, data, "apple", "region/trash")
    assert not scene.object_in_region(model, data, "apple", "table_a")
    # the sink basin catches a cup the same way
    scene.place_object(model, data, "cup", data.site_xpos[h.regions["sink"]] + [0, 0, 0.2])
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert scene.object_in_region(model, data, "cup", "sink")


def test_objects_rest_after_settle():
    model, data, h = scene.compile_world()
    before = {n: data.xpos[b].copy() for n, b in h.objects.items()}
    scene.settle(model, data, 0.5)
    for n, b in h.objects.items():
        assert np.linalg.norm(data.xpos[b] - before[n]) < 5e-3, n


def test_render_scene_cameras_and_fps(world):
    model, data, h = world
    renderer = mujoco.Renderer(model, 64, 64)
    for cam in h.cameras:
        renderer.update_scene(data, cam)
        img = renderer.render()
        assert img.shape == (64, 64, 3) and img.std() > 5.0, cam
    n, t0 = 100, time.perf_counter()
    for _ in range(n):
        renderer.update_scene(data, "cam/table_a_front")
        renderer.render()
    fps = n / (time.perf_counter() - t0)
    print(f"\nscene render 64x64 (no robot): {fps:.0f} fps")
    renderer.close()


def test_randomization_is_deterministic_and_restorable():
    model, data, h = scene.compile_world()
    base = model.mat_rgba.copy()

    def apply(seed):
        rng = np.random.default_rng(seed)
        scene.randomize_colors(model, h, rng)
        scene.randomize_background(model, h, rng)
        scene.randomize_lighting(model, h, rng)
        return (
            model.mat_rgba.copy(),
            model.geom_matid.copy(),
            model.light_diffuse.copy(),
            model.light_pos.copy(),
        )

    a, b = apply(3), apply(3)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert not np.allclose(a[0], base)
    white, black = h.object_materials["white_box"], h.object_materials["black_box"]
    for _ in range(10):
        apply(int(np.random.default_rng(0).integers(1000)))
        assert model.mat_rgba[white, :3].min() > 0.8 and model.mat_rgba[black, :3].max() < 0.2
    scene.restore_appearance(model, h)
    assert np.array_equal(model.mat_rgba, base)
    assert np.array_equal(model.geom_matid, h.defaults["geom_matid"])


def test_distractors_and_sampling():
    cfg = scene.SceneConfig(objects=("apple", "cup"), n_distractors=4, distractor_seed=7)
    model, data, h = scene.compile_world(cfg)
    assert len(h.distractors) == 4
    again = scene.compile_world(cfg)[2]
    assert [model.body(n).id for n in h.distractors] == [
        model.body(n).id for n in again.distractors
    ]
    xy = np.array([data.xpos[h.objects[n]][:2] for n in ("apple", "cup", *h.distractors)])
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
    assert dist.min() > 0.08
    for n in h.distractors:
        assert scene.object_in_region(model, data, n, "table_a")

    rng = np.random.default_rng(0)
    pts = scene.sample_positions(rng, {"a": (0, 0), "b": (0.1, 0)}, radius=0.15, min_separation=0.1)
    assert np.linalg.norm(pts["a"]) <= 0.15 and np.linalg.norm(pts["b"] - [0.1, 0]) <= 0.15
    assert np.linalg.norm(pts["a"] - pts["b"]) >= 0.1
    ood = [np.linalg.norm(scene.sample_in_annulus(rng, (1, 1), 0.2, 0.3) - 1) for _ in range(50)]
    assert 0.2 <= min(ood) and max(ood) <= 0.3 + 1e-9
    start, yaw = scene.sample_robot_start(rng)
    assert np.linalg.norm(start - scene.ROBOT_START) <= 0.3 and abs(yaw) <= np.radians(10)
    assert scene.choose_target(np.random.default_rng(1)) in scene.RISE_OBJECTS
    dx, dy = scene.sample_on_support(rng, "table_a", (-0.2, 0.0), radius=0.2)
    assert abs(dx) <= 0.34 and abs(dy) <= 0.74
    scene.swap_objects(model, data, "apple", "cup")
    mujoco.mj_forward(model, data)
    assert np.allclose(data.xpos[h.objects["apple"]][:2], xy[1], atol=1e-6)
