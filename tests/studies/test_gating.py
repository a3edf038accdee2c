"""The RISE gating study: segmented-data guard, tables, detection scores, figures, the full
config's validation and seeds, the held-out split, the measured rollout caps, and the training
records of real (tiny) trainings on a synthetic segmented dataset."""

import dataclasses
import math

import numpy as np
import pytest

from wamlab import cache, keys
from wamlab.data import DatasetWriter, FeatureSpec
from wamlab.errors import ConfigError
from wamlab.io import save_json
from wamlab.seeds import HELD_OUT_SEED
from wamlab.studies import gating
from wamlab.studies.gating.config import ATTEMPTS_PER_EPISODE, MIN_ROLLOUT_FACTOR
from wamlab.studies.verdicts import gating as verdicts
from wamlab.viz.save import figure_caption, save_numbers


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
    assert cfg.checkpoint_steps() == [300, 600, 900] and not cfg.held_out and cfg.rollout_factor is None
    q = gating.GatingConfig.quick()
    assert q.checkpoint_steps() == [3, 6] and q.workers == 1
    assert q.collect_config().segmented and q.collect_config().episodes == 8  # two per subtask, one held out
    assert q.held_out and q.rollout_factor >= MIN_ROLLOUT_FACTOR and q.rollout_cap_max == 12
    assert gating.policy_config(q, "GR00T").n_experts == 1
    assert gating.policy_config(q, "RISE (energy-guided only)").training_mode == "energy_only"


def test_full_config_validates_and_its_seeds_are_disjoint():
    full = gating.GatingConfig.full(seed=3)
    assert full.seed == 3 and gating.GatingConfig.full() == dataclasses.replace(full, seed=0)
    assert full.episodes_per_subtask == 50 and full.collect_config().episodes == 200
    assert (full.train_steps, full.eval_every, full.patience, full.val_fraction) == (4000, 100, 5, 0.1)
    assert full.trials >= 30 and 10 <= full.fig5_trials < full.trials
    assert full.rollout_factor == 3.0 and full.rollout_cap_max is None
    assert full.checkpoint_steps() == list(range(500, 4001, 500))
    # RISE hands off to Eq. 22 before the earliest plateau stop (the first evaluation, then `patience` more)
    assert full.warmup_steps < full.eval_every * (full.patience + 1)
    assert full.val_batches * full.batch_size >= 0.1 * 200 * 64  # the whole held-out set (segments < 64 frames)
    demo = set(range(full.data_seed, full.data_seed + ATTEMPTS_PER_EPISODE * 200 + 10))
    evaluation = set(gating.eval_seeds(full, full.eval_trials))
    assert min(evaluation) == HELD_OUT_SEED and len(evaluation) == 30 and not evaluation & demo
    assert set(gating.eval_seeds(full, full.fig5_trials)) <= evaluation


@pytest.mark.parametrize(("field", "value"), [
    ("trials", 0), ("episodes_per_subtask", 0), ("train_steps", 1.5), ("batch_size", True), ("lr", -1.0),
    ("val_fraction", 1.0), ("patience", 0), ("curve_task", "Pick"), ("rollout_factor", 1.0),
    ("rollout_cap_max", 0), ("max_steps", (("MovePick", 10),)), ("warmup_steps", 900), ("preset", ""),
    ("policy_overrides", [("dim", 8)]),
])
def test_config_errors_are_one_line_and_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"^GatingConfig.{field}") as err:
        gating.GatingConfig(**{field: value})
    assert "\n" not in str(err.value)


def test_config_rejects_overlapping_seeds_and_a_warm_up_past_the_earliest_stop():
    with pytest.raises(ConfigError, match=r"^GatingConfig.eval_seed=400: evaluation seeds 400..429 overlap") as err:
        dataclasses.replace(gating.GatingConfig.full(), eval_seed=400)
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="^GatingConfig.warmup_steps .* earliest plateau stop"):
        dataclasses.replace(gating.GatingConfig.full(), warmup_steps=600)
    gating.GatingConfig(warmup_steps=600, train_steps=900)  # no held-out split: no plateau stop
    with pytest.raises(ConfigError, match="^GatingConfig.val_fraction .* episodes_per_subtask >= 2"):
        gating.GatingConfig(episodes_per_subtask=1, val_fraction=0.5)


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


# ----------------------------------------------------------------------------------
# seeds, caps and the held-out split on a synthetic segmented dataset

SUBTASKS = ("walk to the table", "pick up the cup", "carry the cup to the sink", "put the cup in the sink")


def write_segmented(root, per_subtask, lengths=(12, 10, 14, 11), seeds=None, image=False):
    """A segmented dataset as the collection writes one: episode i records subtask i mod 4 with
    its instruction, ``lengths[k]`` frames for subtask k; ``image``: with RISE's inputs (state,
    16-d action, head camera) so that a policy of the ``test`` preset trains on it."""
    feats = {keys.ACTION: FeatureSpec.vector(16), keys.SUBTASK_INDEX: FeatureSpec.scalar("int64"),
             keys.SUBTASK: FeatureSpec.string()}
    if image:
        feats.update({keys.OBS_STATE: FeatureSpec.vector(35), keys.image_key("head"): FeatureSpec.image(32, 32)})
    writer = DatasetWriter(root, 20, feats)
    rng = np.random.default_rng(0)
    for i in range(4 * per_subtask):
        k, n = i % 4, lengths[i % 4]
        frames = {keys.ACTION: rng.normal(size=(n, 16)).astype(np.float32),
                  keys.SUBTASK_INDEX: np.full(n, k, np.int64), keys.SUBTASK: [SUBTASKS[k]] * n}
        if image:
            frames[keys.OBS_STATE] = rng.normal(size=(n, 35)).astype(np.float32)
            frames[keys.image_key("head")] = rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8)
        writer.add_episode(frames, [SUBTASKS[k]] * n)
    writer.finalize()
    seeds = list(range(4 * per_subtask)) if seeds is None else list(seeds)
    save_json(root / "meta/collection.json", {"settings": {"task": "MovePickMovePlace", "segmented": True},
                                              "episodes": [{"seed": s} for s in seeds], "skipped_attempts": []})
    return root


def test_rollout_caps_are_measured_on_the_expert_demonstrations(tmp_path):
    root = write_segmented(tmp_path / "d", 2, lengths=(30, 20, 50, 40))
    info = gating.assert_segmented(root)
    assert info["mean_length"] == {0: 30.0, 1: 20.0, 2: 50.0, 3: 40.0}
    assert [gating.task_segments(t) for t in gating.HORIZONS.values()] == [(0, 1), (1, 2, 3), (0, 1, 2, 3)]
    assert gating.expert_mean_lengths(info["mean_length"]) == {"MovePick": 50.0, "PickMovePlace": 110.0,
                                                               "MovePickMovePlace": 140.0}
    full = gating.GatingConfig.full()
    assert gating.rollout_caps(full, root) == {"MovePick": 150, "PickMovePlace": 330, "MovePickMovePlace": 420}
    odd = dataclasses.replace(full, rollout_factor=1.55, rollout_cap_max=200)
    assert gating.rollout_caps(odd, root) == {"MovePick": math.ceil(1.55 * 50), "PickMovePlace": 171,
                                              "MovePickMovePlace": 200}
    assert gating.rollout_caps(gating.GatingConfig(), root) == dict(gating.GatingConfig().max_steps)


def test_evaluation_seeds_are_checked_against_the_collection(tmp_path):
    full = gating.GatingConfig.full()
    gating.check_eval_seeds(full, write_segmented(tmp_path / "ok", 1))
    clash = write_segmented(tmp_path / "clash", 1, seeds=[0, 1, HELD_OUT_SEED + 7, 3])
    assert HELD_OUT_SEED + 7 in gating.demonstration_seeds(clash)
    with pytest.raises(ConfigError, match=rf"^GatingConfig.eval_seed: evaluation seeds \[{HELD_OUT_SEED + 7}\] are "
                                          "demonstration seeds") as err:
        gating.check_eval_seeds(full, clash)
    assert "\n" not in str(err.value)


def test_the_held_out_split_takes_a_share_of_every_subtask(tmp_path):
    root = write_segmented(tmp_path / "d", 10)
    full = gating.GatingConfig.full()
    train_eps, val_eps = gating.split_demonstrations(full, root)
    assert sorted(train_eps + val_eps) == list(range(40)) and not set(train_eps) & set(val_eps)
    assert sorted(e % 4 for e in val_eps) == [0, 1, 2, 3]  # one of each subtask's ten
    assert gating.split_demonstrations(full, root) == (train_eps, val_eps)  # drawn from the seed
    assert gating.split_demonstrations(dataclasses.replace(full, seed=1), root) != (train_eps, val_eps)
    assert gating.split_demonstrations(gating.GatingConfig(), root) == (list(range(40)), [])


# ----------------------------------------------------------------------------------
# real tiny trainings: the training records and the rollout jobs


def _tiny(**changes):
    """The quick config on the ``test`` preset (no frozen encoder), trained on the synthetic data."""
    base = dict(preset="test", episodes_per_subtask=2, train_steps=8, batch_size=4, lr_warmup=0, warmup_steps=2,
                val_fraction=0.5, eval_every=2, patience=1, val_batches=2, save_every=4, trials=2, curve_trials=1,
                workers=1)
    return gating.GatingConfig(**{**base, **changes})


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory, one_thread_per_module):
    """RISE trained to a plateau (patience 1) and GR00T stopped by its cap while improving
    (two evaluations, patience 5), on a synthetic segmented dataset, in a fresh cache."""
    folder = tmp_path_factory.mktemp("gating_runs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WAMLAB_CACHE", str(folder / "cache"))
        mp.delenv("WAMLAB_FRESH", raising=False)
        cache.STATS.reset()
        root = write_segmented(folder / "data", 2, image=True)
        plateau, capped = _tiny(), _tiny(train_steps=4, patience=5)
        runs = {"RISE": gating.train_method(plateau, "RISE", root), "GR00T": gating.train_method(capped, "GR00T", root)}
        records = {"GR00T": gating.training_record(capped, runs["GR00T"]),
                   "RISE": gating.training_record(plateau, runs["RISE"])}
        yield {"root": root, "runs": runs, "records": records, "cfg": plateau}
        cache.STATS.reset()


def test_training_records_carry_the_curve_and_the_stop(tiny_runs):
    rise, groot = tiny_runs["records"]["RISE"], tiny_runs["records"]["GR00T"]
    for record, cap in ((rise, 8), (groot, 4)):
        steps = [c["step"] for c in record["curve"]]
        assert record["step_cap"] == cap and steps == list(range(2, record["stop_step"] + 1, 2))
        assert all(c["val_loss"] > 0 and c["train_loss"] > 0 for c in record["curve"])
        best = min(record["curve"], key=lambda c: c["val_loss"])
        assert record["best_step"] == best["step"] and record["best_val_loss"] == pytest.approx(best["val_loss"])
        assert record["tested_checkpoint"] == f"best_{record['best_step']:08d}"
        assert record["kept_checkpoints"][-1] == f"step_{record['stop_step']:08d}"
        assert record["held_out_episodes"] == sorted(record["held_out_episodes"]) and record["train_episodes"] == 4
        assert record["steps_per_s"] > 0
    assert (rise["stop_reason"], rise["converged"]) == ("plateau", True) and rise["stop_step"] < 8
    assert (groot["stop_reason"], groot["converged"], groot["stop_step"]) == ("max_steps", False, 4)


def test_training_records_say_whether_rise_was_tested_on_a_warm_up_checkpoint(tiny_runs):
    cfg, runs = tiny_runs["cfg"], tiny_runs["runs"]
    records = gating.training_records(cfg, {"GR00T": runs["GR00T"], "RISE": runs["RISE"]})
    assert list(records) == ["GR00T", "RISE"] and records["GR00T"]["best_in_warmup"] is None
    assert records["RISE"]["best_in_warmup"] is (records["RISE"]["best_step"] <= cfg.warmup_steps)
    rows = gating.training_rows(records)
    assert [r["method"] for r in rows] == ["GR00T", "RISE"] and all("curve" not in r for r in rows)
    assert rows[1]["stop_step"] == records["RISE"]["stop_step"]


def test_rollout_jobs_use_the_tested_and_the_kept_checkpoints(tiny_runs):
    cfg, runs = tiny_runs["cfg"], tiny_runs["runs"]
    caps = {"MovePick": 5, "PickMovePlace": 6, "MovePickMovePlace": 7}
    jobs = gating.table_jobs(cfg, {m: runs["RISE"] for m in gating.METHODS}, caps)
    tested = tiny_runs["records"]["RISE"]["tested_checkpoint"]
    assert len(jobs) == len(gating.METHODS) * 3 * cfg.trials and {j[3] for j in jobs} == {tested}
    assert {(j[1], j[4]) for j in jobs} == set(caps.items())
    curve = gating.curve_jobs(cfg, runs, caps)
    assert {(j[0], j[3]) for j in curve} == {(m, c) for m in ("GR00T", "RISE")
                                             for c in tiny_runs["records"][m]["kept_checkpoints"]}
    assert {j[2] for j in curve} == {cfg.eval_seed} and {j[4] for j in curve} == {5}


def test_training_numbers_give_the_convergence_claim_and_the_learning_curve_figure(tiny_runs, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    records = tiny_runs["records"]
    save_numbers(records, "training", tmp_path)
    claim = verdicts.convergence_claim(verdicts._read_numbers(tmp_path, "training"))
    assert claim.verdict == "disagrees" and claim.ours == "1 of 2: GR00T (stopped at 4 of 4)"
    fig = gating.plot_learning_curves(records)
    assert len(fig.axes[0].get_lines()) >= 4  # two curves, their stop lines (and best rings, caps)
    assert "stop step" in figure_caption(fig) and "Unitree G1" in figure_caption(fig)
