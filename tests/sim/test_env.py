"""WamEnv: Gymnasium API conformance, determinism, bad input, divergence, motion, registry."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from wamlab.sim import env as wenv
from wamlab.sim.embodiment import Keypoints
from wamlab.sim.motion import MotionSpec, encode_motion
from wamlab.sim.tasks import task_names

TASK = "MovePick"  # starts with a walk: the body moves at once


@pytest.fixture(scope="module")
def robot_env():
    e = wenv.make(TASK)
    yield e
    e.close()


def _hold(env) -> np.ndarray:
    """A valid action: mid-range joint targets, hands open, walk slowly forward while turning."""
    a = (env.action_space.low + env.action_space.high) / 2
    lay = env.world.embodiment.action_layout(env.config.action_mode)
    a[lay["hands"]] = 0.0
    a[lay["locomotion"]] = [0.3, 0.0, 0.4]
    return a.astype(np.float32)


def test_gymnasium_checker_robot():
    e = gym.make(wenv.env_id(TASK))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # unbounded Box / non-normalised action notes
        check_env(e.unwrapped, skip_render_check=False)
    e.close()


def test_gymnasium_checker_human_autopilot():
    e = wenv.make(TASK, embodiment="human", autopilot=True, render_mode="rgb_array")
    assert e.action_space.shape == (0,)
    assert "state" not in e.observation_space.spaces  # human episodes: video + motion only
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        check_env(e, skip_render_check=False)
    obs, _ = e.reset(seed=3)
    m0 = obs["motion"].copy()
    for _ in range(5):
        obs, *_ = e.step(np.zeros(0, np.float32))
    assert not np.allclose(obs["motion"], m0)  # the expert moves the body
    assert e.render().shape == (wenv.RENDER_SIZE, wenv.RENDER_SIZE, 3)
    e.close()


def test_spaces_and_info(robot_env):
    obs, info = robot_env.reset(seed=0)
    assert obs in robot_env.observation_space
    assert set(obs["images"]) == {"head", "wrist_left", "wrist_right"}
    assert obs["motion"].shape == (MotionSpec.DIM,) and obs["motion"].dtype == np.float32
    assert robot_env.action_space.shape == (robot_env.world.action_dim,)
    for key in ("success", "progress", "subtask_index", "subtasks_done", "privileged"):
        assert key in info
    assert 0.0 <= info["progress"] <= 1.0
    assert robot_env.metadata["render_fps"] == round(1 / robot_env.world.control_dt)


def test_same_seed_same_actions_same_observations():
    envs = [wenv.make(TASK), wenv.make(TASK)]
    rng = np.random.default_rng(0)
    actions = [
        envs[0].action_space.low
        + rng.random(envs[0].action_space.shape)
        * (envs[0].action_space.high - envs[0].action_space.low)
        for _ in range(4)
    ]
    traj = []
    for e in envs:
        obs, _ = e.reset(seed=7)
        seq = [obs]
        for a in actions:
            seq.append(e.step(a.astype(np.float32))[0])
        traj.append(seq)
        e.close()
    for o1, o2 in zip(*traj):
        for cam in o1["images"]:
            np.testing.assert_array_equal(o1["images"][cam], o2["images"][cam])
        np.testing.assert_array_equal(o1["state"], o2["state"])
        np.testing.assert_array_equal(o1["motion"], o2["motion"])
    # a different seed gives a different start (position randomisation)
    obs_a, _ = envs[0].reset(seed=7)
    obs_b, _ = envs[0].reset(seed=8)
    assert not all(np.array_equal(obs_a["images"][c], obs_b["images"][c]) for c in obs_a["images"])


def test_bad_actions_raise(robot_env):
    robot_env.reset(seed=0)
    n = robot_env.action_space.shape[0]
    with pytest.raises(ValueError, match="shape"):
        robot_env.step(np.zeros(n + 1))
    with pytest.raises(ValueError, match="shape"):
        robot_env.step(np.zeros((1, n)))
    bad = np.zeros(n)
    bad[2] = np.nan
    with pytest.raises(ValueError, match=r"NaN.*\[2\]"):
        robot_env.step(bad)
    bad[2] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        robot_env.step(bad)
    with pytest.raises(ValueError, match="numeric"):
        robot_env.step(np.array(["a"] * n))
    obs, *_ = robot_env.step(_hold(robot_env))  # still usable after rejected actions
    assert obs in robot_env.observation_space


@pytest.mark.parametrize("value", [1e12, np.nan])
def test_forced_divergence_terminates_with_error(robot_env, value):
    robot_env.reset(seed=0)
    robot_env.step(_hold(robot_env))
    robot_env.world.data.qvel[:] = value
    obs, reward, terminated, truncated, info = robot_env.step(_hold(robot_env))
    assert terminated and not truncated and reward == 0.0
    assert "diverged" in info["error"] or info["error"]
    assert np.isfinite(obs["state"]).all() and np.isfinite(obs["motion"]).all()
    assert obs in robot_env.observation_space
    with pytest.raises(RuntimeError, match="reset"):
        robot_env.step(_hold(robot_env))
    obs, info = robot_env.reset(seed=0)  # reset recovers
    assert np.isfinite(obs["state"]).all() and "error" not in info


def test_incremental_motion_equals_encode_motion_of_history(robot_env):
    obs, _ = robot_env.reset(seed=1)
    w = robot_env.world
    kps = [w.embodiment.keypoints(w.model, w.data)]
    motions = [obs["motion"]]
    for _ in range(12):
        obs, *_ = robot_env.step(_hold(robot_env))
        kps.append(w.embodiment.keypoints(w.model, w.data))
        motions.append(obs["motion"])
    ref = encode_motion(kps)
    np.testing.assert_allclose(np.stack(motions), ref.astype(np.float32), rtol=0, atol=1e-6)
    assert (
        np.abs(ref[1:, MotionSpec.YAW_RATE]).max() > 1e-3
    )  # the walk turned: heading terms exercised


def test_motion_tracker_matches_encode_motion_exactly_on_a_wild_trajectory():
    rng = np.random.default_rng(0)
    T = 50
    kps = []
    for t in range(T):
        yaw, pitch = 3.0 * np.sin(0.4 * t) + rng.normal(), rng.normal()
        c, s, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        kps.append(
            Keypoints(
                head_pos=rng.normal(size=3) + [0, 0, 1.2],
                head_rot=Rz @ Ry,
                hands=rng.normal(size=(2, 3)),
                feet=rng.normal(size=(2, 3)),
            )
        )
    tr = wenv.MotionTracker()
    got = np.stack([tr.start(kps[0])] + [tr.update(k) for k in kps[1:]])
    np.testing.assert_allclose(got, encode_motion(kps), rtol=0, atol=1e-12)


def test_truncation_at_max_steps_and_sparse_reward(monkeypatch):
    e = wenv.make(TASK, max_steps=3)
    e.reset(seed=0)
    a = _hold(e)
    assert e.step(a)[3] is False and e.step(a)[3] is False
    _, r, term, trunc, _ = e.step(a)
    assert trunc and not term and r == 0.0
    e.reset(seed=0)
    monkeypatch.setattr(e.world, "success", lambda: True)
    _, r, term, trunc, info = e.step(a)
    assert r == 1.0 and term and not trunc and info["success"]
    _, r, *_ = e.step(a)
    assert r == 0.0  # sparse: paid once
    e.close()


def test_gymnasium_make_every_registered_task_id():
    ids = wenv.register_envs()
    assert len(ids) == len(task_names())
    assert all(i.startswith("wamlab/") and i.endswith("-v0") and i in gym.registry for i in ids)
    e = gym.make(wenv.env_id(TASK), max_steps=5)
    obs, info = e.reset(seed=0)
    obs, r, term, trunc, info = e.step(e.action_space.sample())
    assert obs["motion"].shape == (22,) and isinstance(r, float)
    assert e.unwrapped.world.task.name == TASK
    e.close()


def test_ee_mode_and_human_without_autopilot():
    e = wenv.make(TASK, action_mode="ee")
    assert e.action_space.shape == (17,)
    e.reset(seed=0)
    obs, *_ = e.step(np.zeros(17, np.float32))
    assert obs in e.observation_space
    e.close()
    h = wenv.make(TASK, embodiment="human")  # no autopilot: the body stands still
    obs0, _ = h.reset(seed=0)
    obs1, *_ = h.step(np.zeros(0, np.float32))
    np.testing.assert_allclose(obs1["motion"], obs0["motion"], atol=1e-2)  # IK settles by mm
    with pytest.raises(ValueError, match="shape"):
        h.step(np.zeros(3))
    h.close()


def test_sim_bench_quick_reports_overhead(tmp_path):
    import json

    from wamlab import bench

    assert bench.run("sim", out_dir=tmp_path, quick=True) == 0
    res = json.loads((tmp_path / "sim.json").read_text())["results"]
    for key in (
        "physics_steps_per_s",
        "render_frames_per_s",
        "env_steps_per_s",
        "bare_loop_steps_per_s",
    ):
        assert res[key] > 0
    assert res["env_overhead_x"] > 0.5  # the number itself is reported, not asserted (shared CPU)
