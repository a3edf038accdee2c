import numpy as np
import pytest

from wamlab import keys
from wamlab.sim.embodiment import Keypoints
from wamlab.sim.motion import encode_motion
from wamlab.viz import rerun_log


class FakeRec:
    def __init__(self):
        self.logs, self.times = [], []

    def set_time(self, timeline, **kw):
        self.times.append((timeline, kw))

    def log(self, path, archetype, static=False):
        self.logs.append((None if static else self.times[-1], path, archetype))


def _episode(T=6, N=5):
    rng = np.random.default_rng(0)
    head = np.stack([np.array([0.1 * t, 0.0, 1.5]) for t in range(T)])
    kp = Keypoints(head_pos=head, head_rot=np.repeat(np.eye(3)[None], T, 0),
                   hands=head[:, None] + np.array([[0.3, 0.2, -0.4], [0.3, -0.2, -0.4]]),
                   feet=head[:, None] + np.array([[0.0, 0.1, -1.5], [0.0, -0.1, -1.5]]))
    tracks = rng.normal(size=(T, N, 3))
    return {
        keys.image_key("head"): rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
        keys.depth_key("head"): rng.random((T, 8, 8)).astype(np.float32),
        rerun_log.TRACKS: tracks,
        rerun_log.TRACKS_VISIBLE: rng.random((T, N)) > 0.3,
        rerun_log.SCENE_FLOW: tracks - tracks[:1],
        keys.OBS_MOTION: encode_motion(head_pos=kp.head_pos, head_rot=kp.head_rot, hands=kp.hands, feet=kp.feet),
        keys.ACTION: rng.normal(size=(T, 3)),
        keys.SUBTASK_INDEX: np.array([0, 0, 0, 1, 1, 1]),
        rerun_log.SUBTASK: np.array(["pick apple"] * 3 + ["place apple"] * 3),
    }


def test_logged_keys_are_the_dataset_keys():
    assert rerun_log.TRACKS == keys.OBS_TRACKS and rerun_log.TRACKS_VISIBLE == keys.OBS_TRACKS_VISIBLE
    assert rerun_log.DEPTH_PREFIX + "head" == keys.depth_key("head")
    assert rerun_log.SUBTASK == keys.SUBTASK


def test_log_episode_logs_every_stream_on_the_timeline():
    rec, ep = FakeRec(), _episode()
    assert rerun_log.log_episode(rec, ep, fps=10) == 6
    paths = {p for _, p, _ in rec.logs}
    assert {"cameras/head/rgb", "cameras/head/depth", "scene/tracks", "scene/flow", "motion/keypoints",
            "motion", "action", "subtask", "events"} <= paths
    assert ("time", {"duration": 0.5}) in rec.times and ("frame", {"sequence": 5}) in rec.times
    events = [a for _, p, a in rec.logs if p == "events"]
    assert len(events) == 2  # logged only when the subtask changes


def test_decoded_motion_keypoints_follow_the_head():
    import rerun as rr

    rec, ep = FakeRec(), _episode()
    rerun_log.log_episode(rec, ep, fps=10)
    kps = [a for _, p, a in rec.logs if p == "motion/keypoints"]
    assert all(isinstance(a, rr.Points3D) for a in kps)
    # the canonical frame starts at the head's ground point: the head is at height 1.5
    first = kps[0].positions.as_arrow_array().to_numpy(zero_copy_only=False)
    np.testing.assert_allclose(np.stack(first)[0], [0.0, 0.0, 1.5], atol=1e-6)


def test_bad_episode_names_the_problem(tmp_path):
    with pytest.raises(ValueError, match="different lengths"):
        rerun_log.log_episode(FakeRec(), {keys.ACTION: np.zeros((3, 2)), keys.OBS_STATE: np.zeros((4, 2))}, fps=10)
    with pytest.raises(ValueError, match=".rrd"):
        rerun_log.open_recording(save=tmp_path / "x.txt")


def test_rrd_file_is_written(tmp_path):
    path = tmp_path / "ep.rrd"
    rec = rerun_log.open_recording("wamlab-test", save=path)
    rerun_log.log_episode(rec, _episode(), fps=10)
    rec.flush()
    rec.disconnect()
    assert path.stat().st_size > 1000


def _listening_addresses(port: int) -> set[str]:
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except FileNotFoundError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


def test_live_viewer_binds_loopback_only():
    proc, grpc_url, web_url = rerun_log.serve_viewer()
    try:
        port = int(grpc_url.split(":")[2].split("/")[0])
        addrs = _listening_addresses(port)
        assert addrs == {"0100007F"}, addrs  # 127.0.0.1, and nothing else
        assert web_url.startswith("http://127.0.0.1:")
    finally:
        rerun_log.stop_viewer(proc)
    assert _listening_addresses(port) == set()  # the real viewer binary is gone too


def test_scalars_are_one_entity_per_signal_with_named_series():
    import rerun as rr

    rec, ep = FakeRec(), _episode()
    rerun_log.log_episode(rec, ep, fps=10, names={keys.ACTION: ["vx", "vy", "yaw_rate"]})
    static = {p: a for when, p, a in rec.logs if when is None and isinstance(a, rr.SeriesLines)}
    names = static["action"].names.as_arrow_array().to_pylist()
    assert names == ["vx", "vy", "yaw_rate"]
    assert len(static["motion"].names.as_arrow_array().to_pylist()) == 22
    per_frame = [a for when, p, a in rec.logs if when is not None and p == "action"]
    assert len(per_frame) == 6 and all(isinstance(a, rr.Scalars) for a in per_frame)
    boundary = [a for _, p, a in rec.logs if p == "events"][1]
    assert "boundary" in boundary.text.as_arrow_array().to_pylist()[0]


def _rrd_entities(path) -> dict[str, set[str]]:
    from rerun.chunk import RrdReader

    entities: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream():
        entities.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    return entities


def test_rollout_recording_holds_the_3d_scene(tmp_path):
    """A recorded rollout has per-step transforms of the robot's and the objects' bodies, their
    shapes, camera frusta, named multi-series scalars and a blueprint (read back from the .rrd)."""
    from rerun.chunk import RrdReader

    from wamlab.sim import env as wenv

    env = wenv.make("PushToMark", autopilot=True)
    try:
        obs, _ = env.reset(seed=0)
        streams = rerun_log.RolloutStreams(env)
        streams.frame(env, obs)
        for _ in range(3):
            obs, _, _, _, info = env.step(None)
            streams.action(info["action"])
            streams.frame(env, obs)
        objects = [b for b in streams.scene.body_names if b in ("block", "apple", "cup", "bowl")]
        path = tmp_path / "rollout.rrd"
        rec = rerun_log.open_recording("wamlab-test", save=path)
        assert streams.log(rec, fps=20, prefix="episode_000") == 4
        rec.flush()
        rec.disconnect()
    finally:
        env.close()
    ents = _rrd_entities(path)
    root = "/episode_000/scene"
    pelvis = f"{root}/bodies/g1_pelvis"
    assert "Transform3D:translation" in ents[pelvis] and "Transform3D:quaternion" in ents[pelvis]
    assert objects and all("Transform3D:translation" in ents[f"{root}/bodies/{o}"] for o in objects)
    shapes = {c.split(":")[0] for e, cols in ents.items() if e.startswith(f"{root}/bodies/") for c in cols}
    assert {"Mesh3D", "Boxes3D"} <= shapes
    for cam in keys.CAMERAS:
        assert {"Pinhole:image_from_camera", "Transform3D:translation", "Image:buffer"} <= ents[f"{root}/cameras/{cam}"]
    assert {"Scalars:scalars", "SeriesLines:names"} <= ents["/episode_000/action"]
    assert {"Scalars:scalars", "SeriesLines:names"} <= ents["/episode_000/state"]
    assert "TextLog:text" in ents["/episode_000/events"]
    # the pelvis moves: one transform per step on the frame timeline
    rows = sum(c.num_rows for c in RrdReader(str(path)).stream()
               if c.entity_path == pelvis and not c.is_static)
    assert rows == 4
    assert RrdReader(str(path)).blueprints()  # the layout travels with the file
