"""Gating-based transition detection (Eq. 23-24) and scoring."""

import numpy as np
import pytest

from wamlab.models.rise import transitions as T


def test_regions_of_eq23_include_the_thresholds_in_the_ambiguous_region():
    g = [0.0, 0.29, 0.3, 0.5, 0.7, 0.71, 1.0]
    assert T.gate_regions(g, 0.7).tolist() == [0, 0, 1, 1, 1, 2, 2]
    with pytest.raises(ValueError, match="delta"):
        T.gate_regions(g, 0.5)


def test_rule_fires_exactly_on_confident_to_ambiguous_entries():
    # loco (0.1) -> ambiguous at 5 -> manip at 8 -> ambiguous at 11 -> loco at 13 -> ambiguous at 16
    trace = [0.1] * 5 + [0.5] * 3 + [0.9] * 3 + [0.5] * 2 + [0.1] * 3 + [0.5] * 2
    assert T.transition_events(trace, delta=0.7, window=1) == [5, 11, 16]


def test_rule_ignores_ambiguous_to_confident_and_direct_jumps():
    # starts ambiguous (no y_-1), leaves to manip, jumps manip -> loco directly, stays ambiguous
    trace = [0.5, 0.5, 0.9, 0.9, 0.1, 0.1, 0.9, 0.5, 0.5, 0.5, 0.8]
    ev = T.transition_events(trace, delta=0.7, window=1)
    assert ev == [7]  # only manip -> ambiguous
    assert T.transition_events([0.5] * 10, 0.7) == []
    assert T.transition_events([0.1, 0.9] * 5, 0.7) == []


def test_moving_average_and_online_detector_equal_the_offline_rule():
    rng = np.random.default_rng(0)
    trace = np.clip(np.repeat(rng.random(30), 4) + rng.normal(0, 0.05, 120), 0, 1)
    for window in (1, 3, 5):
        ma = T.moving_average(trace, window)
        ref = [trace[max(0, t - window + 1): t + 1].mean() for t in range(len(trace))]
        assert np.allclose(ma, ref)
        det = T.GatingTransitionDetector(0.7, window)
        online = [t for t, g in enumerate(trace) if det.update(g)]
        assert online == T.transition_events(trace, 0.7, window)
        det.reset()
        assert det.region is None


def test_moving_average_suppresses_a_one_step_dip():
    trace = [0.05] * 6 + [0.5] + [0.05] * 6
    assert T.transition_events(trace, 0.7, window=1) == [6]
    assert T.transition_events(trace, 0.7, window=5) == []


def test_match_transitions_precision_recall_and_lags():
    m = T.match_transitions([10, 52, 90], [12, 50, 200], tolerance=5)
    assert (m["tp"], m["fp"], m["fn"]) == (2, 1, 1)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert sorted(m["lags"]) == [-2, 2]
    # one detection cannot match two boundaries
    m = T.match_transitions([20], [18, 22], tolerance=5)
    assert (m["tp"], m["fp"], m["fn"]) == (1, 0, 1)
    assert T.match_transitions([], [], 5)["precision"] is None


def test_rerun_episode_logs_the_gate_as_a_time_series(tmp_path):
    from wamlab.viz.rerun_log import log_episode, open_recording

    n = 4
    tr = T.RolloutTrace(task="MovePick", seed=0, transitions="gating", success=False, progress=0.5, steps=n,
                        subtasks_done=[True, False], subtask_done_steps=[2, None],
                        instructions=["walk to the table", "pick up the cup"], boundaries=[2], detections=[3],
                        triggers=[3], gate=[[0.9, 0.1]] * 3 + [[0.5, 0.5]], gbar=[0.1] * 3 + [0.2],
                        instruction_index=[0, 0, 0, 1], subtask_index=[0, 0, 1, 1],
                        frames=[np.zeros((8, 8, 3), np.uint8)] * n)
    ep = T.rerun_episode(tr)
    assert ep["gating"].shape == (n, 2) and list(ep["subtask"]) == ["walk to the table"] * 3 + ["pick up the cup"]
    rec = open_recording("test", save=tmp_path / "g.rrd")
    assert log_episode(rec, ep, fps=20.0) == n
    rec.flush()
    assert (tmp_path / "g.rrd").stat().st_size > 0
    tr.frames = None
    with pytest.raises(ValueError, match="keep_frames"):
        T.rerun_episode(tr)
