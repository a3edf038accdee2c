"""Tests for ground-truth point tracks and cumulative scene flow (FLOMO §3.2-3.3)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from wamlab.sim.camera import project  # noqa: E402
from wamlab.sim.render import Renderer  # noqa: E402
from wamlab.sim.sceneflow import (  # noqa: E402
    SceneFlowRecorder,
    body_poses,
    cumulative_flow,
    flow_percentiles,
    flow_quantisation_error,
    flow_to_rgb,
    rgb_to_flow,
    sample_query_points,
    scatter_to_grid,
    to_camera_frame,
    track_points,
    visibility,
)

XML = """
<mujoco>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1"/>
    <geom type="plane" size="3 3 0.1" rgba="0.5 0.5 0.5 1"/>
    <body name="box" mocap="true" pos="0 0 0.15">
      <geom type="box" size="0.12 0.12 0.12" rgba="0.9 0.2 0.2 1"/>
    </body>
    <body name="plate" pos="0.27 0 0.6">
      <geom type="box" size="0.07 0.35 0.01" rgba="0.2 0.9 0.2 1"/>
    </body>
    <body name="head" mocap="true" pos="0 -1.2 1.4">
      <camera name="moving" xyaxes="1 0 0 0 1.4 1.2" fovy="35"/>
    </body>
    <camera name="fixed" pos="0 -1.2 1.4" xyaxes="1 0 0 0 1.4 1.2" fovy="35"/>
  </worldbody>
</mujoco>
"""

T = 16


def _quat_z(a: float) -> np.ndarray:
    return np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _box_motion(t: int) -> tuple[np.ndarray, float]:
    """Known rigid motion of the box at frame t: translation along +x and a turn about z."""
    return np.array([0.35 * t / (T - 1), 0.02 * t / (T - 1), 0.0]), np.deg2rad(30.0) * t / (T - 1)


@pytest.fixture(scope="module")
def world():
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = Renderer(model, {"fixed": "fixed", "moving": "moving"})
    yield model, data, renderer
    renderer.close()


def _rollout(model, data, renderer, camera="fixed", head_motion=False):
    """Move the box by the known motion; return frames, poses and the applied transforms."""
    box = model.body("box").mocapid[0]
    head = model.body("head").mocapid[0]
    c0 = np.array([0.0, 0.0, 0.15])
    frames, poses, transforms = [], [], []
    for t in range(T):
        dt, a = _box_motion(t)
        data.mocap_pos[box] = c0 + dt
        data.mocap_quat[box] = _quat_z(a)
        data.mocap_pos[head] = np.array([0.0, -1.2, 1.4]) + (
            np.array([0.01, 0.005, 0.0]) * t if head_motion else 0.0
        )
        data.mocap_quat[head] = _quat_z(np.deg2rad(0.5) * t) if head_motion else [1, 0, 0, 0]
        mujoco.mj_forward(model, data)
        frames.append(renderer.render(data, camera, rgb=False, depth=True, segmentation=True))
        poses.append(body_poses(data))
        # world transform taking the box's frame-0 points to frame t: x -> R (x - c0) + c0 + dt
        transforms.append((_rz(a), c0, dt))
    return frames, poses, transforms


def _stack_poses(poses):
    return np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses])


def test_query_points_on_box_surface(world):
    model, data, renderer = world
    frames, poses, _ = _rollout(model, data, renderer)
    f0 = frames[0]
    box = model.body("box").id
    q = sample_query_points(
        f0.depth, f0.seg, f0.K, f0.T_world_cam, grid=(64, 64), bodies=[box], body_poses0=poses[0]
    )
    assert len(q) > 150 and np.all(q.body == box)
    # every point lies on the box's surface: its largest local coordinate is the half size
    np.testing.assert_allclose(np.abs(q.local).max(axis=1), 0.12, atol=2e-4)
    uv0, _ = project(q.world, f0.K, f0.T_world_cam)
    np.testing.assert_allclose(uv0, q.uv, atol=1e-4)
    np.testing.assert_allclose(q.uv % 1.0, 0.5)
    # a coarser grid samples a subset; all bodies (floor = world body 0, plate) when unfiltered
    q16 = sample_query_points(
        f0.depth, f0.seg, f0.K, f0.T_world_cam, grid=(16, 16), body_poses0=data
    )
    assert q16.grid == (16, 16) and len(q16) <= 256 and {0, box} <= set(q16.body.tolist())


def test_flow_is_exact_rigid_transform(world):
    model, data, renderer = world
    frames, poses, transforms = _rollout(model, data, renderer)
    f0 = frames[0]
    q = sample_query_points(
        f0.depth, f0.seg, f0.K, f0.T_world_cam, bodies=[model.body("box").id], body_poses0=poses[0]
    )
    tracks = track_points(q, _stack_poses(poses))
    assert tracks.shape == (T, len(q), 3)
    expected = np.stack([(q.world - c0) @ R.T + c0 + dt for R, c0, dt in transforms])
    np.testing.assert_allclose(tracks, expected, atol=1e-6)
    flow = cumulative_flow(to_camera_frame(tracks, f0.T_world_cam))
    R0 = f0.T_world_cam[:3, :3]
    np.testing.assert_allclose(flow, (expected - q.world) @ R0, atol=1e-6)
    np.testing.assert_array_equal(flow[0], 0.0)

    # reprojected tracks land on the box's mask in later frames (depth-test visibility only)
    box = model.body("box").id
    depth = np.stack([f.depth for f in frames])
    seg = np.stack([f.seg for f in frames])
    vis = visibility(tracks, depth, f0.K, np.stack([f.T_world_cam for f in frames]), tol=0.01)
    assert vis[0].all()
    for t in range(1, T):
        uv, _ = project(tracks[t, vis[t]], f0.K, frames[t].T_world_cam)
        on_box = seg[t][np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)] == box
        assert on_box.mean() >= 0.95, (t, on_box.mean())


def test_visibility_false_behind_occluder(world):
    model, data, renderer = world
    frames, poses, _ = _rollout(model, data, renderer)
    f0 = frames[0]
    box, plate = model.body("box").id, model.body("plate").id
    q = sample_query_points(
        f0.depth, f0.seg, f0.K, f0.T_world_cam, bodies=[box], body_poses0=poses[0]
    )
    tracks = track_points(q, _stack_poses(poses))
    depth = np.stack([f.depth for f in frames])
    seg = np.stack([f.seg for f in frames])
    Tc = np.stack([f.T_world_cam for f in frames])
    vis = visibility(tracks, depth, f0.K, Tc, seg, q.body)
    vis_depth_only = visibility(tracks, depth, f0.K, Tc)
    uv, _ = project(tracks[-1], f0.K, Tc[-1])
    under_plate = seg[-1][np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)] == plate
    assert under_plate.sum() > 10  # the plate hides part of the box at the last frame
    assert not vis[-1, under_plate].any() and not vis_depth_only[-1, under_plate].any()
    assert vis[-1, ~under_plate].mean() > 0.3
    assert vis[0].all()
    # out of frame: a point pushed far to the side is never visible
    far = tracks.copy()
    far[:, 0] += [50.0, 0.0, 0.0]
    assert not visibility(far[:, :1], depth, f0.K, Tc).any()


def test_moving_camera_static_points_have_zero_flow(world):
    model, data, renderer = world
    frames, poses, transforms = _rollout(model, data, renderer, camera="moving", head_motion=True)
    f0 = frames[0]
    q = sample_query_points(
        f0.depth, f0.seg, f0.K, f0.T_world_cam, grid=(32, 32), body_poses0=poses[0]
    )
    tracks = track_points(q, _stack_poses(poses))
    flow = cumulative_flow(to_camera_frame(tracks, f0.T_world_cam))
    static = q.body == 0
    assert static.sum() > 100
    np.testing.assert_allclose(flow[:, static], 0.0, atol=1e-9)
    moving = q.body == model.body("box").id
    R, c0, dt = transforms[-1]
    expected = ((q.world[moving] - c0) @ R.T + c0 + dt - q.world[moving]) @ f0.T_world_cam[:3, :3]
    np.testing.assert_allclose(flow[-1, moving], expected, atol=1e-6)
    assert not np.allclose(frames[-1].T_world_cam, f0.T_world_cam)


def test_recorder_window(world):
    model, data, renderer = world
    box = model.body("box").id
    rec = SceneFlowRecorder(renderer, "fixed", T=T, bodies=[box], record_rgb=True)
    with pytest.raises(RuntimeError):
        rec.step(model, data)
    mocap = model.body("box").mocapid[0]
    data.mocap_pos[mocap] = [0, 0, 0.15]
    data.mocap_quat[mocap] = [1, 0, 0, 0]
    mujoco.mj_forward(model, data)
    q = rec.start(model, data)
    for t in range(1, T):
        dt, a = _box_motion(t)
        data.mocap_pos[mocap] = np.array([0, 0, 0.15]) + dt
        data.mocap_quat[mocap] = _quat_z(a)
        mujoco.mj_forward(model, data)
        done = rec.step(model, data)
        assert done == (t == T - 1)
    with pytest.raises(RuntimeError):
        rec.step(model, data)
    w = rec.result()
    N = len(q)
    assert w.tracks.shape == w.flow.shape == w.tracks_world.shape == (T, N, 3)
    assert w.visible.shape == (T, N) and w.uv.shape == (T, N, 2) and w.rgb.shape == (T, 64, 64, 3)
    np.testing.assert_array_equal(w.flow[0], 0.0)
    assert w.visible[0].all() and w.visible[-1].mean() < w.visible[0].mean()
    R, c0, dt = _rz(_box_motion(T - 1)[1]), np.array([0, 0, 0.15]), _box_motion(T - 1)[0]
    np.testing.assert_allclose(w.tracks_world[-1], (q.world - c0) @ R.T + c0 + dt, atol=1e-6)
    grid, valid = scatter_to_grid(w.flow, q)
    assert grid.shape == (T, 64, 64, 3) and valid.sum() == N
    np.testing.assert_array_equal(grid[:, ~valid], 0.0)


def test_flow_rgb_round_trip_within_quantisation():
    rng = np.random.default_rng(0)
    flows = [rng.normal(0, [0.05, 0.1, 0.02], (16, 300, 3)) for _ in range(4)]
    lo, hi = flow_percentiles(flows, q=(1, 99))
    allf = np.concatenate([f.reshape(-1, 3) for f in flows])
    np.testing.assert_allclose(lo, np.percentile(allf, 1, axis=0))
    np.testing.assert_allclose(hi, np.percentile(allf, 99, axis=0))
    F = flows[0]
    rgb = flow_to_rgb(F, lo, hi)
    assert rgb.dtype == np.uint8 and rgb.shape == F.shape
    back = rgb_to_flow(rgb, lo, hi)
    inside = (F >= lo) & (F <= hi)
    err = np.abs(back - F)
    bound = flow_quantisation_error(lo, hi)
    assert np.all(err[inside] <= np.broadcast_to(bound, F.shape)[inside] + 1e-12)
    np.testing.assert_allclose(back[~inside], np.clip(F, lo, hi)[~inside], atol=1e-12)
    assert rgb[(F <= lo).all(-1)].max(initial=0) == 0
    # masks select which vectors count toward the percentiles
    lo_m, hi_m = flow_percentiles(flows[0], masks=np.zeros((16, 300), bool) | (np.arange(300) < 10))
    np.testing.assert_allclose(lo_m, np.percentile(flows[0][:, :10].reshape(-1, 3), 1, axis=0))
    with pytest.raises(ValueError, match="hi"):
        flow_to_rgb(F, hi, lo)
