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

    def log(self, path, archetype):
        self.logs.append((self.times[-1], path, archetype))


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
            "action/0", "action/2", "events"} <= paths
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
