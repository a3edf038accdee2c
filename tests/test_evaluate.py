"""Closed-loop evaluation (wamlab.evaluate): metrics, batch format, expert, BC, workers, errors."""

import json
import math

import numpy as np
import pytest
import torch

from wamlab import cli, keys
from wamlab.errors import ConfigError
from wamlab.evaluate import (
    EpisodeRecord,
    EvalResult,
    ObservationAdapter,
    evaluate,
    format_table,
    load_for_eval,
    subtask_success,
    task_progress,
)

SHORT_TASK = "Pick"  # one subtask, ~30 control steps for the expert
STATE_DIM, ACTION_DIM = 35, 16  # G1 proprioception, "joint" actions


pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- metrics


def _record(i, done, success=None):
    return EpisodeRecord(index=i, seed=i, success=all(done) if success is None else success,
                         progress=task_progress(done), steps=10, subtasks_done=list(done),
                         subtask_done_steps=[3 if d else None for d in done])


def test_task_progress_matches_flomo_definition():
    S = 4
    for k in range(1, S + 1):  # failure at subtask k of S: subtasks 1..k-1 done
        done = [True] * (k - 1) + [False] * (S - k + 1)
        assert task_progress(done) == pytest.approx((k - 1) / S)
    assert task_progress([True] * S) == 1.0
    assert task_progress([True, False, True]) == pytest.approx(1 / 3)  # only the ordered prefix counts
    with pytest.raises(ValueError):
        task_progress([])

    # 3 episodes of a 3-subtask task: success, failure at subtask 2, failure at subtask 1
    eps = [_record(0, [True, True, True]), _record(1, [True, False, False]), _record(2, [False, False, False])]
    res = EvalResult(policy="p", task="T", episodes=eps, subtask_kinds=["pick", "move", "place"],
                     subtask_names=["a", "b", "c"])
    assert res.success_rate == pytest.approx(1 / 3)
    assert res.task_progress == pytest.approx((1 + 1 / 3 + 0) / 3)  # = 4/9 by hand
    assert res.subtask_success == pytest.approx([2 / 3, 1 / 3, 1 / 3])
    assert subtask_success([e.subtasks_done for e in eps]) == res.subtask_success
    row = res.to_rows()[0]
    assert row["SR"] == pytest.approx(1 / 3) and row["S2 move"] == pytest.approx(1 / 3)
    assert res.latency_ms == {"min": None, "avg": None, "max": None, "calls": 0}
    assert len(res.to_rows(per_episode=True)) == 3


# ----------------------------------------------------------------------------- batch format


def test_adapter_gives_the_training_batch_of_window_dataset(tmp_path):
    """Feeding a recorded episode frame by frame gives exactly WindowDataset + collate's batch."""
    from wamlab.data import (
        DatasetWriter,
        Normalizer,
        WamDataset,
        WindowDataset,
        collate,
        wamlab_features,
    )

    hw, T, task = (8, 10), 7, "put the apple in the bowl"
    feats = wamlab_features(state_dim=5, action_dim=3, cameras=("head",), image_hw=hw, depth_cameras=("head",))
    rng = np.random.default_rng(0)
    ep = {
        keys.image_key("head"): rng.integers(0, 256, (T, *hw, 3)).astype(np.uint8),
        keys.depth_key("head"): rng.integers(0, 5000, (T, *hw)).astype(np.uint16),
        keys.OBS_STATE: rng.standard_normal((T, 5)).astype(np.float32),
        keys.OBS_MOTION: rng.standard_normal((T, 22)).astype(np.float32),
        keys.ACTION: rng.standard_normal((T, 3)).astype(np.float32),
        keys.ACTION_AVAILABLE: np.ones(T, bool),
        keys.SUBTASK_INDEX: np.zeros(T, np.int64), keys.SUBTASK: ["pick"] * T, keys.EMBODIMENT: "robot",
    }
    w = DatasetWriter(tmp_path / "ds", 20, feats)
    w.add_episode(ep, task)
    w.finalize()
    ds = WamDataset(tmp_path / "ds")
    obs_keys = [keys.OBS_STATE, keys.image_key("head"), keys.depth_key("head"), keys.OBS_MOTION]
    norm = Normalizer(ds.stats, {keys.OBS_STATE: "quantile", keys.ACTION: "quantile"})
    windows = WindowDataset(ds, context=3, decimation=2, horizon=2, keys=obs_keys)
    adapter = ObservationAdapter(obs_keys, normalizer=norm.state_dict(), context=3, decimation=2)
    adapter.reset()
    for t in range(T):
        obs = {"images": {"head": ep[keys.image_key("head")][t]},
               "depth": {"head": ep[keys.depth_key("head")][t].astype(np.float32) / np.float32(1000.0)},
               "state": ep[keys.OBS_STATE][t], "motion": ep[keys.OBS_MOTION][t], "instruction": task}
        got = adapter(obs)
        want = norm.normalize(collate([windows[t]]))
        for k in obs_keys + [keys.pad_key(k) for k in obs_keys]:
            assert got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]), (t, k)
        assert got[keys.TASK] == want[keys.TASK] and got[keys.EMBODIMENT] == want[keys.EMBODIMENT]
        assert torch.equal(got[keys.FRAME_INDEX], want[keys.FRAME_INDEX])
        for m in (keys.MASK_VIDEO, keys.MASK_MOTION, keys.MASK_ACTION):
            assert torch.equal(got[m], want[m]), m
    a = torch.tensor([[0.5, -1.0, 2.0]])
    env_a = adapter.action(a)
    assert env_a.dtype == np.float64
    assert np.allclose(env_a, norm.unnormalize({keys.ACTION: a})[keys.ACTION][0].double().numpy())
    with pytest.raises(ValueError, match="observation.tracks"):
        ObservationAdapter([keys.OBS_TRACKS])


def test_env_frames_equal_what_collect_records():
    """In closed loop the adapter sees, frame for frame, the arrays `wamlab collect` writes."""
    from wamlab.data.collect import CollectConfig, record_episode
    from wamlab.sim.env import WamEnv

    frames, _, rec = record_episode(CollectConfig(task=SHORT_TASK, episodes=1), 0)
    obs_keys = [keys.OBS_STATE, keys.image_key("head"), keys.OBS_MOTION]
    adapter = ObservationAdapter(obs_keys)
    env = WamEnv(SHORT_TASK, cameras=("head",), autopilot=True)
    obs, _ = env.reset(seed=0)
    for t in range(rec["length"]):
        got = adapter.frame(obs)
        for k in obs_keys:
            assert np.array_equal(got[k], frames[k][t]), (t, k)
        obs, *_ = env.step(None)
    env.close()


# ----------------------------------------------------------------------------- expert


@pytest.fixture(scope="module")
def expert_result():
    return evaluate("expert", SHORT_TASK, episodes=3, seed=0, progress=False)


def test_scripted_expert_solves_a_short_task(expert_result, tmp_path):
    res = expert_result
    assert res.success_rate == 1.0 and res.task_progress == 1.0 and res.subtask_success == [1.0]
    assert [e.seed for e in res.episodes] == [0, 1, 2]
    assert all(e.error is None and 0 < e.steps < 200 for e in res.episodes)
    lat = res.latency_ms
    assert lat["calls"] == sum(e.steps for e in res.episodes)
    assert 0 < lat["min"] <= lat["avg"] <= lat["max"] < math.inf
    assert res.num_parameters is None and res.policy == "expert"
    from wamlab.data.collect import CollectConfig, expert_rollout, start_attempt

    cfg = CollectConfig(task=SHORT_TASK, episodes=3)
    for e in res.episodes:  # the expert row is the data collection's expert, seed for seed
        world, expert = start_attempt(cfg, e.index, render=False)
        ref = expert_rollout(world, expert, cfg.step_limit())
        world.close()
        assert (e.success, e.steps, e.subtask_done_steps) == (ref.success, ref.steps, ref.subtask_done_steps)
    path = res.save(tmp_path / "expert.json")
    assert json.loads(path.read_text())["metrics"]["success_rate"] == 1.0
    back = EvalResult.load(path)
    assert [e.outcome() for e in back.episodes] == [e.outcome() for e in res.episodes]
    assert "SR 1.000 (3/3)" in res.summary()
    assert "| expert | Pick | 3 | 1.00 | 1.00 | 1.00 |" in format_table(res)


def _outcome(e):
    return (e.success, e.progress, e.steps, e.subtasks_done, e.subtask_done_steps, e.error)


def test_a_shorter_step_limit_is_the_long_rollouts_cut_short():
    """``EvalResult.within(c)`` against rollouts actually run with limit ``c``: before the
    pick, between pick and place, and after the success of a two-subtask task."""
    long = evaluate("expert", "PutInBowl", episodes=1, seed=0, max_steps=150, progress=False)
    (ep,) = long.episodes
    pick, place = ep.subtask_done_steps
    assert ep.success and pick is not None and pick < place == ep.steps
    for cut in (pick - 3, (pick + place) // 2, place, place + 5):
        direct = evaluate("expert", "PutInBowl", episodes=1, seed=0, max_steps=cut, progress=False)
        assert [_outcome(e) for e in long.within(cut).episodes] == [_outcome(e) for e in direct.episodes], cut
        assert long.within(cut).max_steps == cut
    assert long.within((pick + place) // 2).subtask_success == [1.0, 0.0]
    with pytest.raises(ConfigError, match="beyond the limit"):
        long.within(151)


def test_results_do_not_depend_on_the_worker_count(expert_result):
    two = evaluate("expert", SHORT_TASK, episodes=3, seed=0, workers=2, progress=False)
    assert [e.outcome() for e in two.episodes] == [e.outcome() for e in expert_result.episodes]
    assert len({e.action_digest for e in two.episodes}) == 3  # the actions themselves matched


def test_live_meshcat_and_rerun_file(tmp_path):
    from wamlab.sim.view import RecordingVisualizer

    vis = RecordingVisualizer()
    rrd = tmp_path / "rollouts.rrd"
    res = evaluate("expert", SHORT_TASK, episodes=1, seed=1, live="meshcat", vis=vis, rerun_save=rrd,
                   progress=False, log_fn=lambda s: None)
    assert res.success_rate == 1.0
    assert len(vis.commands()) > 50 and "wamlab" in vis.static_html()  # scene mirrored, poses streamed
    assert rrd.is_file() and rrd.stat().st_size > 1000
    with pytest.raises(ValueError, match="workers=1"):
        evaluate("expert", SHORT_TASK, episodes=2, workers=2, live="meshcat")


# ----------------------------------------------------------------------------- a real policy


def _tiny_bc():
    from wamlab.policy import make_policy

    torch.manual_seed(0)
    return make_policy("bc", action_dim=ACTION_DIM, state_dim=STATE_DIM, cameras=("head",), chunk_size=4,
                       n_action_steps=2, image_size=32, vision_width=4, vision_out_dim=8, num_keypoints=4,
                       state_hidden=8, hidden_dim=16, device="cpu")


def _normalizer():
    from wamlab.data import Normalizer

    stats = {keys.OBS_STATE: {"q01": [-1.0] * STATE_DIM, "q99": [1.0] * STATE_DIM},
             keys.ACTION: {"q01": [-0.5] * ACTION_DIM, "q99": [0.5] * ACTION_DIM}}
    return Normalizer(stats, {keys.OBS_STATE: "quantile", keys.ACTION: "quantile"})


def test_random_bc_policy_runs_closed_loop():
    policy = _tiny_bc()
    res = evaluate(policy, "PutInBowl", episodes=1, max_steps=6, normalizer=_normalizer(), progress=False)
    (ep,) = res.episodes
    assert ep.steps == 6 and ep.error is None and not ep.success and ep.progress == 0.0
    lat = res.latency_ms
    assert lat["calls"] == 6 and all(math.isfinite(lat[k]) and lat[k] > 0 for k in ("min", "avg", "max"))
    assert lat["min"] <= lat["avg"] <= lat["max"]
    assert res.num_parameters == policy.num_parameters() and res.action_mode == "joint"
    assert res.subtask_kinds == ["pick", "place"] and res.subtask_success == [0.0, 0.0]


# ----------------------------------------------------------------------------- checkpoints and CLI


def _save(dirpath, name="bc", normalization="ok"):
    from wamlab.checkpoint import save_checkpoint

    policy = _tiny_bc()
    cfg = {"policy": {"name": name, "config": policy.config.to_dict()}, "train": {}}
    extra = {"step": 1}
    if normalization == "ok":
        extra["normalization"] = _normalizer().state_dict()
    elif normalization == "null":
        extra["normalization"] = None
    save_checkpoint(dirpath, policy.state_dict(), cfg, extra)
    return policy


def test_bad_checkpoints_raise_errors_naming_them(tmp_path):
    for how in ("null", "missing"):
        ckpt = tmp_path / f"no_norm_{how}"
        _save(ckpt, normalization=how)
        with pytest.raises(ValueError, match=r"no normalization stats") as exc:
            evaluate(ckpt, "PutInBowl", episodes=1, progress=False)
        assert str(ckpt) in str(exc.value) and how in str(exc.value)
    ckpt = tmp_path / "alien"
    _save(ckpt, name="nosuchpolicy")
    with pytest.raises(ValueError, match="nosuchpolicy") as exc:
        load_for_eval(ckpt)
    assert str(ckpt) in str(exc.value) and "not a known policy" in str(exc.value)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_for_eval(tmp_path / "nowhere")


def test_cli_eval_of_a_run_folder_and_of_the_expert(tmp_path, capsys):
    policy = _save(tmp_path / "run" / "checkpoints" / "step_00000001")  # a train output folder
    loaded, norm, ckpt = load_for_eval(tmp_path / "run", device="cpu")
    assert ckpt.name == "step_00000001" and norm is not None
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), policy.state_dict().values()))

    out = tmp_path / "bc.json"
    rc = cli.main(["eval", str(tmp_path / "run"), "--task", "PutInBowl", "--episodes", "1", "--max-steps", "3",
                   "--device", "cpu", "--no-progress", "--out", str(out)])
    assert rc == 0
    saved = json.loads(out.read_text())
    assert saved["policy"] == "bc" and saved["episodes"][0]["steps"] == 3
    assert saved["checkpoint"].endswith("step_00000001")

    rc = cli.main(["eval", "expert", "--task", SHORT_TASK, "--episodes", "1", "--no-progress"])
    assert rc == 0
    assert "SR 1.000 (1/1)" in capsys.readouterr().out
    _save(tmp_path / "raw", normalization="null")
    rc = cli.main(["eval", str(tmp_path / "raw"), "--task", "PutInBowl", "--episodes", "1", "--max-steps", "2",
                   "--device", "cpu", "--no-progress", "--no-normalization"])
    assert rc == 0
    rc = cli.main(["eval", str(tmp_path / "missing"), "--task", SHORT_TASK, "--episodes", "1"])
    assert rc == 2 and "missing" in capsys.readouterr().err
