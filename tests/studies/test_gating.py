"""The RISE gating study: segmented-data guard, tables, detection scores, figures."""

import numpy as np
import pytest

from wamlab import keys
from wamlab.data import DatasetWriter, FeatureSpec
from wamlab.io import save_json
from wamlab.studies import gating


def write(root, episodes, *, segmented=True, task="MovePickMovePlace"):
    """episodes: list of (subtask indices per frame, instruction per frame)."""
    feats = {keys.ACTION: FeatureSpec.vector(2), keys.SUBTASK_INDEX: FeatureSpec.scalar("int64"),
             keys.SUBTASK: FeatureSpec.string()}
    w = DatasetWriter(root, 20, feats)
    for idx, texts in episodes:
        n = len(idx)
        w.add_episode({keys.ACTION: np.zeros((n, 2), np.float32), keys.SUBTASK_INDEX: np.asarray(idx, np.int64),
                       keys.SUBTASK: list(texts)}, list(texts))
    w.finalize()
    save_json(root / "meta/collection.json", {"settings": {"task": task, "segmented": segmented}})
    return root


def test_assert_segmented_accepts_subtask_episodes(tmp_path):
    root = write(tmp_path / "ok", [([0] * 3, ["walk to the table"] * 3), ([1] * 2, ["pick up the cup"] * 2),
                                   ([1] * 2, ["pick up the apple"] * 2)])
    info = gating.assert_segmented(root)
    assert info["episodes"] == 3 and info["per_subtask"] == {0: 1, 1: 2}


def test_assert_segmented_rejects_long_horizon_demonstrations(tmp_path):
    spans = write(tmp_path / "spans", [([0, 0, 1, 1], ["walk to the table"] * 2 + ["pick up the cup"] * 2)])
    with pytest.raises(AssertionError, match="spans subtasks"):
        gating.assert_segmented(spans)
    long = "Walk to the table, pick up the apple and put it in the sink."
    lh = write(tmp_path / "long", [([0] * 2, [long] * 2)])
    with pytest.raises(AssertionError, match="long-horizon instruction"):
        gating.assert_segmented(lh)
    whole = write(tmp_path / "whole", [([0] * 2, ["walk to the table"] * 2)], segmented=False)
    with pytest.raises(AssertionError, match="not a segmented collection"):
        gating.assert_segmented(whole)


def test_paper_table_averages_are_the_row_means():
    for m, avg in gating.PAPER_TABLE_I_AVERAGE.items():
        rows = [r[m] for r in gating.PAPER_TABLE_I]
        assert abs(sum(rows) / len(rows) - avg) < 0.06
    by = gating.paper_by_horizon()
    assert by["2-subtask"]["RISE"] == pytest.approx(280 / 3)
    assert by["4-subtask"]["GR00T"] == pytest.approx(70.0)


def trace(method, task, success, progress, step=900, transitions="oracle", gate=None, boundaries=(),
          detections=()):
    return {"method": method, "task": task, "success": success, "progress": progress, "step": step,
            "transitions": transitions, "gate": gate if gate is not None else [[0.5, 0.5]] * 5,
            "boundaries": list(boundaries), "detections": list(detections)}


def test_success_table_and_curve_values():
    ts = [trace("RISE", "MovePick", True, 1.0), trace("RISE", "MovePick", False, 0.5),
          trace("GR00T", "MovePick", False, 0.0), trace("GR00T", "MovePick", False, 0.5),
          trace("RISE", "MovePickMovePlace", True, 1.0)]
    table = gating.success_table(ts)
    row = {r["horizon"]: r for r in table}
    assert row["2-subtask"]["RISE"] == 50.0 and row["2-subtask"]["RISE TP"] == 75.0
    assert row["2-subtask"]["GR00T"] == 0.0 and row["2-subtask"]["GR00T TP"] == 25.0
    assert row["3-subtask"]["RISE"] is None
    assert row["Average"]["RISE"] == 75.0 and row["Average"]["paper RISE"] == 87.3
    assert row["4-subtask"]["paper GR00T"] == 70.0
    curve = gating.training_curve(ts + [trace("RISE", "MovePick", True, 1.0, step=300)])
    assert [(r["method"], r["step"], r["SR"]) for r in curve if r["task"] == "MovePick"] == [
        ("GR00T", 900, 0.0), ("RISE", 300, 100.0), ("RISE", 900, 50.0)]


def test_detection_scores_closed_loop_and_offline():
    # oracle-driven two-expert rollout: gate loco -> ambiguous at step 4 (boundary at 5)
    g1 = [0.1, 0.1, 0.1, 0.1, 0.5, 0.5, 0.9, 0.9]
    off = trace("RISE w/o warm-up", "MovePick", True, 1.0, gate=[[1 - g, g] for g in g1], boundaries=[5])
    closed = trace("RISE", "MovePick", False, 0.5, transitions="gating", gate=[[0.5, 0.5]] * 8,
                   boundaries=[10], detections=[3, 30])
    single = trace("GR00T", "MovePick", True, 1.0, gate=[[1.0]] * 8, boundaries=[5])
    rows = {r["method"]: r for r in gating.detection_scores([off, closed, single], tolerance=5, delta=0.7,
                                                           window=1)}
    assert "GR00T" not in rows
    assert rows["RISE w/o warm-up"]["mode"] == "offline"
    assert (rows["RISE w/o warm-up"]["precision"], rows["RISE w/o warm-up"]["recall"]) == (1.0, 1.0)
    assert rows["RISE w/o warm-up"]["mean_lag_steps"] == -1.0
    r = rows["RISE"]
    assert r["mode"] == "closed loop" and (r["detections"], r["matched"], r["boundaries"]) == (2, 0, 1)
    assert r["precision"] == 0.0 and r["recall"] == 0.0


def test_config_checkpoints_and_quick():
    cfg = gating.GatingConfig(train_steps=900, curve_points=3)
    assert cfg.checkpoint_steps() == [300, 600, 900]
    q = gating.GatingConfig.quick()
    assert q.checkpoint_steps() == [3, 6] and q.workers == 1
    assert q.collect_config().segmented and q.collect_config().episodes == 4
    assert gating.policy_config(q, "GR00T").n_experts == 1
    assert gating.policy_config(q, "RISE (energy-guided only)").training_mode == "energy_only"


def test_figures_draw_from_a_trace():
    import matplotlib

    matplotlib.use("Agg")
    t = {"method": "RISE", "task": "MovePick", "seed": 1, "success": False, "progress": 0.5,
         "gate": [[0.9, 0.1]] * 5 + [[0.5, 0.5]] * 5, "gbar": [0.1] * 5 + [0.5] * 5, "boundaries": [4],
         "detections": [5], "instruction_index": [0] * 5 + [1] * 5,
         "instructions": ["walk to the table", "pick up the cup"], "frames": np.zeros((10, 8, 8, 3), np.uint8)}
    fig = gating.plot_gate_trace(t, delta=0.7, n_frames=3)
    assert len(fig.axes) == 4
    assert gating.plot_gate_trace_plotly(t, 0.7).to_html(include_plotlyjs=False)
    rows = gating.success_table([trace("RISE", "MovePick", True, 1.0)])
    assert gating.plot_success_table(rows).axes
