"""``wamlab collect``: datasets read back with the right masks, determinism, kill -9 + resume."""

from __future__ import annotations

import importlib.util
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from wamlab import cli, keys
from wamlab.data import WamDataset, WindowDataset, collate
from wamlab.data import collect as C
from wamlab.data.collect import CollectConfig, collect, read_collection

from .conftest import tree_digest

ROOT = Path(__file__).resolve().parents[2]
# short episodes (the expert does not finish in 18 steps: failures are kept)
ROBOT = CollectConfig("PutInBowl", 2, max_steps=18, image_size=32, depth=True, tracks=True,
                      track_grid=8)
ROBOT_ARGS = ["--max-steps", "18", "--image-size", "32", "--depth", "--tracks", "--track-grid", "8"]
HUMAN = CollectConfig("PutInBowl", 2, embodiment="human", max_steps=18, image_size=32, tracks=True,
                      track_grid=8)


@pytest.fixture(scope="module")
def robot_ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("collect") / "robot"
    collect(ROBOT, root, progress=False)
    return root


@pytest.fixture(scope="module")
def human_ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("collect") / "human"
    collect(HUMAN, root, progress=False)
    return root


def test_robot_dataset_reads_back(robot_ds):
    ds = WamDataset(robot_ds).check()
    assert sorted(p.name for p in robot_ds.iterdir()) == ["data", "meta"]  # staging removed
    assert ds.num_episodes == 2 and ds.fps == 20 and list(ds.episode_lengths) == [18, 18]
    for cam in keys.CAMERAS:
        assert ds.features[keys.image_key(cam)].shape == (32, 32, 3)
        assert ds.features[keys.depth_key(cam)].is_depth
    ep = ds.episode(0)
    assert ep[keys.OBS_STATE].shape == (18, 35) and ep[keys.ACTION].shape == (18, 16)
    assert ep[keys.ACTION_AVAILABLE].all() and not ep[C.NEXT_SUCCESS].any()
    assert set(ep[keys.EMBODIMENT]) == {"robot"}
    assert ep[keys.SUBTASK_INDEX][0] == 0 and ep[keys.SUBTASK][0].startswith("pick up the")
    env_names = ds.features[keys.OBS_ENV_STATE].names
    assert ep[keys.OBS_ENV_STATE].shape == (18, len(env_names)) and "bowl.z" in env_names
    assert np.allclose(ep[keys.OBS_MOTION][0, :2], 0) and ep[keys.OBS_MOTION][0, 2] > 1.0  # head height
    meta = read_collection(robot_ds)
    assert [r["seed"] for r in meta["episodes"]] == [0, 1]
    assert meta["summary"] == {"episodes": 2, "frames": 36, "successes": 0, "attempts_used": 2}
    # the episode is the scripted expert's rollout of seed 0: its first frame renders the same
    world, _ = C.start_attempt(ROBOT, 0, render=True)
    try:
        f = world.renderer.render(world.data, "wrist_left")
        np.testing.assert_array_equal(f.rgb, ep[keys.image_key("wrist_left")][0])
        np.testing.assert_allclose(ep[keys.intrinsics_key("head")][0], world.renderer.intrinsics("head"),
                                   rtol=1e-6)
    finally:
        world.close()


def test_window_masks_robot_and_human(robot_ds, human_ds):
    robot, human = WamDataset(robot_ds), WamDataset(human_ds)
    assert keys.OBS_STATE not in human.features  # human video: video + motion only
    h_ep = human.episode(0, [keys.ACTION, keys.ACTION_AVAILABLE, keys.EMBODIMENT])
    assert not h_ep[keys.ACTION].any() and not h_ep[keys.ACTION_AVAILABLE].any()
    assert set(h_ep[keys.EMBODIMENT]) == {"human"}
    r = WindowDataset(robot, context=2, horizon=4)[5]
    h = WindowDataset(human, context=2, horizon=4)[5]
    assert r[keys.MASK_ACTION] and r[keys.MASK_VIDEO] and r[keys.MASK_MOTION]
    assert not h[keys.MASK_ACTION] and h[keys.MASK_VIDEO] and h[keys.MASK_MOTION]
    assert h[keys.EMBODIMENT] == "human" and r[keys.EMBODIMENT] == "robot"
    batch = collate([r, h])
    assert batch[keys.MASK_ACTION].tolist() == [True, False]
    assert batch[keys.MASK_MOTION].tolist() == [True, True]
    assert batch[keys.ACTION].shape == (2, 4, 16)
    assert batch[keys.pad_key(keys.OBS_STATE)].tolist() == [[False, False], [True, True]]


def test_track_windows_equal_the_scene_flow_recorder(robot_ds):
    from wamlab.sim.sceneflow import SceneFlowRecorder

    ds = WamDataset(robot_ds)
    windows = WindowDataset(ds, horizon=0, keys=[], flow_window=16,
                            flow_camera_key=keys.camera_pose_key("head"))
    starts = C.flow_window_starts(windows)
    assert starts == [0, 16, 18, 34]
    s = windows[starts[1]]  # episode 0's second window: 2 frames, then padding
    assert s[keys.pad_key(keys.FUTURE_TRACKS)].tolist() == [False] * 2 + [True] * 14
    s = windows[0]
    world, expert = C.start_attempt(ROBOT, 0, render=True)
    try:
        rec = SceneFlowRecorder(world.renderer, "head", T=16, grid=(8, 8))
        frames = [0]

        def on_frame(w):
            if frames[0] == 0:
                rec.start(w.model, w.data)
            elif not rec.done:
                rec.step(w.model, w.data)
            frames[0] += 1

        C.expert_rollout(world, expert, 16, on_frame=on_frame)
        win = rec.result()
    finally:
        world.close()
    g = win.query.grid_index
    np.testing.assert_allclose(s[keys.FUTURE_TRACKS].numpy()[:, g], win.tracks, atol=2e-5)
    np.testing.assert_allclose(s[keys.FUTURE_SCENE_FLOW].numpy()[:, g], win.flow, atol=2e-5)
    np.testing.assert_array_equal(s[keys.FUTURE_TRACKS_VISIBLE].numpy()[:, g], win.visible)
    assert np.abs(win.flow).max() > 1e-3  # the robot's arms move in the first window


def test_bytes_do_not_depend_on_workers(robot_ds, tmp_path):
    collect(ROBOT, tmp_path / "w2", workers=2, progress=False)
    assert tree_digest(tmp_path / "w2") == tree_digest(robot_ds)


def _kill_script():
    spec = importlib.util.spec_from_file_location("kill_resume_check", ROOT / "scripts/kill_resume_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_kill_9_then_resume_gives_the_uninterrupted_bytes(robot_ds, tmp_path):
    report = _kill_script().run_check(tmp_path, task=ROBOT.task, episodes=ROBOT.episodes, kills=1,
                                      workers=1, extra=ROBOT_ARGS, trigger="staged",
                                      reference=robot_ds, log=lambda s: None)
    (kill,) = report["kills"]
    assert not kill.get("finished_before_kill") and kill["staged"] == [0]  # killed mid-episode 1
    assert not kill["dataset"] and not kill["problems"]
    assert report["identical"] and report["ok"], report["differing"]


def test_rerun_is_a_no_op_and_other_settings_are_refused(robot_ds, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(robot_ds, root)
    before = tree_digest(root)
    res = collect(ROBOT, root, progress=False)
    assert res.skipped and res.frames == 36 and tree_digest(root) == before
    with pytest.raises(ValueError, match="other settings"):
        collect(CollectConfig("PutInBowl", 2, max_steps=18, image_size=32, seed=5), root, progress=False)
    with pytest.raises(ValueError, match="staging area is gone"):
        collect(CollectConfig(**{**ROBOT.__dict__, "episodes": 3}), root, progress=False)


def test_plan_skips_failures_and_cycles_subtasks(monkeypatch, tmp_path):
    """only_success / segmented: episode i = the (i div K)-th good attempt of class i mod K."""
    def fake_probe(cfg, attempt):
        seed = cfg.seed_of(attempt)
        return {"attempt": attempt, "seed": seed, "subtask": cfg.subtask_of(attempt),
                "usable": seed % 5 != 4, "success": seed % 3 != 1, "reason": "x"}

    monkeypatch.setattr(C, "probe_attempt", fake_probe)
    cfg = CollectConfig("PutInBowl", 4, only_success=True, seed=0)
    plan, skipped = C._plan(cfg, tmp_path / "a", C._Runner(1), progress=False)
    assert [a for a, _ in plan] == [0, 2, 3, 5] and all(ok for _, ok in plan)
    assert [s["attempt"] for s in skipped] == [1, 4]
    seg = CollectConfig("MovePickMovePlace", 6, segmented=True, seed=0)  # K = 4, failures kept
    plan, skipped = C._plan(seg, tmp_path / "b", C._Runner(1), progress=False)
    attempts = [a for a, _ in plan]
    assert [a % 4 for a in attempts] == [0, 1, 2, 3, 0, 1]
    assert attempts == [0, 1, 2, 3, 8, 5] and [s["attempt"] for s in skipped] == [4]  # seed 4 unusable
    # probes are cached on disk: planning again runs none
    monkeypatch.setattr(C, "probe_attempt", lambda *a: pytest.fail("probed again"))
    assert C._plan(seg, tmp_path / "b", C._Runner(1), progress=False)[0] == plan


def test_segmented_episodes_record_one_subtask_each(tmp_path):
    cfg = CollectConfig("MovePickMovePlace", 2, segmented=True, max_steps=4, image_size=16)
    collect(cfg, tmp_path / "seg", progress=False)
    ds = WamDataset(tmp_path / "seg")
    meta = read_collection(tmp_path / "seg")
    assert [r["subtask"] for r in meta["episodes"]] == [0, 1]
    for i in range(2):
        ep = ds.episode(i, [keys.SUBTASK_INDEX, keys.SUBTASK, keys.TASK])
        assert set(ep[keys.SUBTASK_INDEX]) == {i}
        assert ep[keys.TASK][0] == ep[keys.SUBTASK][0] == meta["episodes"][i]["instruction"]


def test_cli_parses_collect_and_both_view_forms():
    parser = cli.build_parser()
    a = parser.parse_args(["collect", "PutInBowl", "--episodes", "3", "--out", "d", "--embodiment",
                           "human", "--workers", "2", "--randomize", "object,position", "--tracks"])
    assert a.func is cli._cmd_collect and a.episodes == 3 and a.tracks and a.workers == 2
    a = parser.parse_args(cli._alias_view_episode(["view", "MovePick", "--seed", "3"]))
    assert a.func is cli._cmd_view and a.task == "MovePick" and a.seed == 3
    argv = cli._alias_view_episode(["--debug", "view", "episode", "d", "--episode", "2", "--serve"])
    a = parser.parse_args(argv)
    assert a.func is cli._cmd_view_episode and a.dir == "d" and a.episode == 2 and a.serve
    a = parser.parse_args(["view-episode", "d", "--save", "x.rrd"])
    assert a.func is cli._cmd_view_episode and a.save == "x.rrd" and a.episode == 0


def test_view_episode_writes_an_rrd(robot_ds, tmp_path):
    from wamlab.viz import episode as ev
    from wamlab.viz import rerun_log

    streams = ev.episode_streams(WamDataset(robot_ds), 1)
    assert len(streams[rerun_log.SCENE_FLOW]) == 18
    np.testing.assert_allclose(streams[rerun_log.SCENE_FLOW][0], 0)  # window start: no flow yet
    path = tmp_path / "ep1.rrd"
    assert cli.main(["view", "episode", str(robot_ds), "--episode", "1", "--save", str(path)]) == 0
    assert path.stat().st_size > 10_000
    assert cli.main(["view", "episode", str(robot_ds), "--episode", "7", "--save", str(path)]) == 2


def test_notebook_helpers(robot_ds, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from wamlab.viz import episode as ev

    ds = WamDataset(robot_ds)
    lo, hi = ev.dataset_flow_percentiles(ds)
    assert (hi > lo).all()
    frames, rgb, valid = ev.flow_rgb_window(ds, 0, 0, lo, hi)
    assert frames.shape == (16, 32, 32, 3) and rgb.shape == (16, 8, 8, 3) and valid.any()
    html = ev.meshcat_html(ds, 0, tmp_path / "m.html", window=0).read_text()
    assert "MeshCat.Viewer" in html and len(html) > 100_000
    again = ev.meshcat_html(ds, 0, tmp_path / "m2.html", window=0).read_text()
    assert again == html  # geometry ids are numbered, not clock-based uuid1: same scene, same bytes
    import uuid

    import meshcat.geometry as mg

    assert mg.uuid is uuid  # the patch is undone


def test_served_view_binds_loopback_and_stops_with_its_children(robot_ds):
    from wamlab.viz import episode as ev

    out = ev.view_episode(robot_ds, 0, serve=True, log=lambda s: None)
    proc, grpc_url, web_url = out["viewer"]
    try:
        assert out["frames"] == 18 and out["rrd"] is None
        assert grpc_url.startswith("rerun+http://127.0.0.1:") and web_url.startswith("http://127.0.0.1:")
    finally:
        children = [int(d.name) for d in Path("/proc").glob("[0-9]*") if _ppid(d) == proc.pid]
        ev.stop_viewer(proc)
    assert children  # the `rerun` wrapper runs the real viewer as its child
    deadline = time.monotonic() + 5
    while any(_state(c) not in (None, "Z") for c in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(_state(c) in (None, "Z") for c in children)


def _ppid(d: Path) -> int | None:
    try:
        stat = (d / "stat").read_text()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2:].split()[1])


def _state(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2:].split()[0]
