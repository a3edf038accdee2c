"""Tests for camera geometry (wamlab.sim.camera) and the renderer wrapper (wamlab.sim.render)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim.camera import (  # noqa: E402
    backproject,
    camera_pose,
    intrinsics,
    jitter_camera,
    pixel_centers,
    project,
    restore_camera,
)
from wamlab.sim.render import Renderer, segmentation_to_body  # noqa: E402

XML = """
<mujoco>
  <visual><quality shadowsize="4096" offsamples="4"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.5 0.5 0.5 1"/>
    <body name="ball" mocap="true" pos="0.4 0.25 0.1">
      <geom type="sphere" size="0.08" rgba="1 0 0 1"/>
    </body>
    <body name="box" pos="-0.3 -0.2 0.3">
      <freejoint/>
      <geom name="boxgeom" type="box" size="0.1 0.1 0.1" rgba="0 0 1 1"/>
    </body>
    <camera name="top" pos="0 0 2" fovy="60"/>
    <camera name="tilt" pos="0.3 -2.2 1.2" xyaxes="1 0.1 0 -0.03 0.3 1" fovy="55"/>
    <camera name="phys" pos="0 0 2" sensorsize="0.02 0.015" focal="0.012 0.014" principal="0.002 0.001"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def world():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = Renderer(
        model, {"top": "top", "tilt": "tilt", "phys": "phys"}, sizes={"tilt": (48, 80)}
    )
    yield model, data, renderer
    renderer.close()


def test_intrinsics_from_fovy():
    model = mujoco.MjModel.from_xml_string(XML)
    K = intrinsics(model, "top", 64, 64)
    f = 32 / np.tan(np.deg2rad(30))
    np.testing.assert_allclose(K, [[f, 0, 32], [0, f, 32], [0, 0, 1]])
    K2 = intrinsics(model, "top", 80, 48)
    np.testing.assert_allclose(
        [K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2]], [24 / np.tan(np.deg2rad(30))] * 2 + [40, 24]
    )
    with pytest.raises(ValueError, match="cam_id"):
        intrinsics(model, "nope", 64, 64)


def test_camera_pose_is_opencv():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    T = camera_pose(model, data, "top")  # MuJoCo camera looks down -z_world with y up = +y_world
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 2])
    uv, z = project(
        np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [0, 0, 3.0]]), np.eye(3), T
    )
    np.testing.assert_allclose(z[:3], 2.0)
    assert uv[1, 0] > 0 and uv[2, 1] < 0  # world +x is image right, world +y is image up
    assert z[3] < 0 and np.isnan(uv[3]).all()  # behind the camera


def test_renderer_forces_fast_quality(world):
    model, _, _ = world
    assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0


def test_render_outputs_and_segmentation(world):
    model, data, renderer = world
    fr = renderer.render(data, "top", depth=True, segmentation=True)
    assert fr.rgb.shape == (64, 64, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth.shape == (64, 64) and fr.depth.dtype == np.float32
    assert fr.seg.shape == (64, 64) and fr.seg.dtype == np.int32
    ball = model.body("ball").id
    box = model.body("box").id
    assert set(np.unique(fr.seg)) == {0, ball, box}  # floor is the world body (0)
    # the ball's mask is centred on the projection of its centre, and it is red there
    uv, _ = project(data.xpos[ball], fr.K, fr.T_world_cam)
    rows, cols = np.nonzero(fr.seg == ball)
    np.testing.assert_allclose([cols.mean() + 0.5, rows.mean() + 0.5], uv, atol=0.5)
    r, c = int(uv[1]), int(uv[0])
    assert fr.rgb[r, c, 0] > 2 * fr.rgb[r, c, 2]
    # background pixels (above the horizon of the finite floor) are -1 for the tilted camera
    ft = renderer.render(data, "tilt", rgb=False, segmentation=True)
    assert ft.rgb is None and ft.seg.shape == (48, 80) and (ft.seg == -1).any()
    # raw MuJoCo format: (objid, objtype); non-geom types map to -1
    raw = np.array(
        [
            [
                [model.geom("boxgeom").id, int(mujoco.mjtObj.mjOBJ_GEOM)],
                [0, int(mujoco.mjtObj.mjOBJ_SITE)],
                [-1, -1],
            ]
        ],
        np.int32,
    )
    np.testing.assert_array_equal(segmentation_to_body(raw, model), [[box, -1, -1]])


def test_depth_matches_analytic_plane(world):
    model, data, renderer = world
    fr = renderer.render(data, "tilt", rgb=False, depth=True, segmentation=True)
    floor = fr.seg == 0
    assert floor.sum() > 500
    uv = pixel_centers(*fr.depth.shape)
    rays = np.concatenate([(uv - fr.K[:2, 2]) / np.diag(fr.K)[:2], np.ones((*uv.shape[:2], 1))], -1)
    d_world = rays @ fr.T_world_cam[:3, :3].T
    s = -fr.T_world_cam[2, 3] / d_world[..., 2]  # ray parameter to z = 0, camera z of the ray is 1
    np.testing.assert_allclose(fr.depth[floor], s[floor], rtol=1e-4)
    # top camera, 2 m above the floor: depth is 2 everywhere on the floor (camera z, not ray length)
    ft = renderer.render(data, "top", rgb=False, depth=True, segmentation=True)
    np.testing.assert_allclose(ft.depth[ft.seg == 0], 2.0, rtol=1e-4)


@pytest.mark.parametrize("cam", ["top", "tilt", "phys"])
def test_project_backproject_round_trip(world, cam):
    _, data, renderer = world
    fr = renderer.render(data, cam, rgb=False, depth=True)
    pts = backproject(fr.depth, fr.K, fr.T_world_cam)
    assert pts.shape == (*fr.depth.shape, 3)
    uv, z = project(pts, fr.K, fr.T_world_cam)
    np.testing.assert_allclose(uv, pixel_centers(*fr.depth.shape), atol=1e-4)
    np.testing.assert_allclose(z, fr.depth, rtol=1e-5)
    sub = np.array([[10.25, 20.75], [3.5, 40.1]])
    pts_sub = backproject(fr.depth, fr.K, fr.T_world_cam, sub)
    np.testing.assert_allclose(project(pts_sub, fr.K, fr.T_world_cam)[0], sub, atol=1e-4)
    with pytest.raises(ValueError, match="uv"):
        backproject(fr.depth, fr.K, fr.T_world_cam, np.array([[-1.0, 2.0]]))


def test_physical_intrinsics_match_render(world):
    model, data, renderer = world
    fr = renderer.render(data, "phys", rgb=False, segmentation=True)
    ball = model.body("ball").id
    uv, _ = project(data.xpos[ball], fr.K, fr.T_world_cam)
    rows, cols = np.nonzero(fr.seg == ball)
    np.testing.assert_allclose([cols.mean() + 0.5, rows.mean() + 0.5], uv, atol=0.6)


def test_jitter_and_restore():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    cid = model.camera("tilt").id
    mujoco.mj_forward(model, data)
    T0 = camera_pose(model, data, cid)
    nominal = jitter_camera(model, cid, np.random.default_rng(0), pos_std=0.02, rot_std_deg=3.0)
    mujoco.mj_forward(model, data)
    T1 = camera_pose(model, data, cid)
    dpos = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    angle = np.degrees(np.arccos(np.clip((np.trace(T0[:3, :3].T @ T1[:3, :3]) - 1) / 2, -1, 1)))
    assert 0 < dpos < 0.15 and 0 < angle < 15
    np.testing.assert_allclose(np.linalg.norm(model.cam_quat[cid]), 1.0)
    restore_camera(model, cid, nominal)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(camera_pose(model, data, cid), T0, atol=1e-12)


def test_renderer_context_manager_and_errors():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with Renderer(model, ["top"], width=32, height=24) as r:
        assert r.cameras == ("top",) and r.size("top") == (24, 32)
        assert r.render(data, "top").rgb.shape == (24, 32, 3)
        with pytest.raises(ValueError, match="camera"):
            r.render(data, "tilt")
    every = Renderer(model)
    assert set(every.cameras) == {"top", "tilt", "phys"}
    every.close()
    with pytest.raises(ValueError, match="cameras"):
        Renderer(model, {"head": "missing"})
