"""wamlab.studies.benchmark: config, ladder stages, ranking, rollout caps, verdicts on synthetic
results (each verdict reached, "disagrees" included), figures and numbers, and one tiny real
run that resumes from the cache."""

import csv
import dataclasses
import json
import math
from fractions import Fraction

import numpy as np
import pytest

from wamlab import cache
from wamlab.errors import ConfigError
from wamlab.evaluate import wilson_interval
from wamlab.studies import benchmark as B
from wamlab.studies.benchmark import cells
from wamlab.studies.findings import AGREES, DISAGREES, NOT_COMPARABLE

ROOT = __import__("pathlib").Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- config


def test_full_and_quick_configs_follow_the_protocol():
    full = B.BenchmarkConfig.full()
    assert full.policies == B.POLICIES and len(set(full.policies)) == 10
    assert full.n_demos == 50 and full.n_trials >= 30 and full.rollout_factor >= 1.5
    assert full.short_tasks == ("PushToMark", "CloseCabinet", "PutInBowl", "MovePick")
    ladder = set(full.short_tasks) | set(full.long_tasks)
    assert {"Move", "Pick", "Place", "PickMovePlace", "MovePickMovePlace", "BoxStowing"} <= ladder
    assert full.top_k >= 1 and set(full.own_tasks) == set(B.PAPER_MODELS)
    assert full.eval_seed >= 1000 * full.n_demos  # held-out seeds far from the demonstrations'
    quick = B.BenchmarkConfig.quick()
    assert len(quick.policies) == 2 and len(quick.short_tasks) == 1 and quick.n_trials == 3
    assert quick.long_cells([]) == [] and quick.n_demos < 10 and quick.steps < 50


def test_a_restricted_config_runs_the_full_configs_cells():
    full = B.BenchmarkConfig.full()
    part = full.restricted(["PushToMark"], ["act", "flow_dit"])
    assert part.short_tasks == ("PushToMark",) and part.policies == ("act", "flow_dit")
    assert part.long_cells(["act"]) == [] and part.top_k == 0
    # a cell's training and evaluation settings are the full run's, so they share cache keys
    for p in part.policies:
        assert part.overrides_for(p) == full.overrides_for(p)
    same = ("n_demos", "n_trials", "steps", "preset", "rollout_factor", "eval_seed", "seed", "image_size")
    assert all(getattr(part, f) == getattr(full, f) for f in same)
    assert full.restricted(["PutInBowl"]).policies == full.policies


@pytest.mark.parametrize("kw, field", [
    ({"n_trials": 0}, "n_trials"), ({"n_demos": 1}, "n_demos"), ({"steps": True}, "steps"),
    ({"policies": ("act", "act")}, "policies"), ({"policies": ()}, "policies"),
    ({"short_tasks": ("NoSuchTask",)}, "short_tasks"), ({"long_tasks": "Move"}, "long_tasks"),
    ({"policy_overrides": {"rise": ["a=1"]}, "policies": ("act",)}, "policy_overrides"),
    ({"train_overrides": ("lr",)}, "override"), ({"rollout_factor": 0.0}, "rollout_factor"),
    ({"rollout_cap_max": 0}, "rollout_cap_max"), ({"own_tasks": {"rise": ("Nope",)}}, "own_tasks"),
    ({"eval_overrides": {"rise": {"n_action_steps": 1}}, "policies": ("act",)}, "eval_overrides"),
    ({"eval_overrides": {"act": {"n_action_steps": [1]}}, "policies": ("act",)}, "eval_overrides"),
    ({"eval_overrides": {"act": 1}, "policies": ("act",)}, "eval_overrides"),
])
def test_config_rejects_bad_fields_naming_them(kw, field):
    with pytest.raises(ConfigError, match=field):
        B.BenchmarkConfig(**kw)


def test_config_round_trips_through_json_and_carries_overrides():
    cfg = B.BenchmarkConfig(policies=("act", "flow_dit"), policy_overrides={"flow_dit": ["state_dropout=0.5"]},
                            train_overrides=["eval_every=50"], own_tasks={"mimo": ["BoxStowing"]},
                            eval_overrides={"flow_dit": {"temporal_ensemble_m": None, "n_action_steps": 1}})
    back = B.BenchmarkConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert cfg.restricted(["PushToMark"], ["act"]).eval_overrides == {}
    assert cfg.restricted(["PushToMark"]).eval_overrides == cfg.eval_overrides
    assert cfg.overrides_for("flow_dit") == ("eval_every=50", "state_dropout=0.5")
    assert cfg.overrides_for("act") == ("eval_every=50",)


def test_long_stage_cells_are_the_promoted_policies_plus_own_tasks():
    cfg = B.BenchmarkConfig(policies=("bc", "act", "mimo", "rise"), short_tasks=("PushToMark", "MovePick"),
                            long_tasks=("Pick", "PickMovePlace"), own_tasks={"rise": ("Move", "PickMovePlace"),
                                                                             "mimo": ("MovePick",), "last": ("Pick",)})
    cells = cfg.long_cells(["act", "rise"])
    # act: its long rungs; mimo: its own task is a short rung (already run); rise: long rungs + Move, ladder order
    assert cells == [("act", "Pick"), ("act", "PickMovePlace"), ("rise", "Pick"), ("rise", "PickMovePlace"),
                     ("rise", "Move")]
    assert cfg.long_cells([]) == [("rise", "PickMovePlace"), ("rise", "Move")]  # tasks off the ladder go last


def _row(policy, task, k, n, *, status="ok", tp=None, stage="short", converged=True, curve=None):
    if status != "ok":
        return {"policy": policy, "task": task, "stage": stage, "status": status, "error": "ValueError: boom",
                "subtasks": 1, "k": None, "n": 0, "success_rate": None, "ci_lo": None, "ci_hi": None}
    lo, hi = wilson_interval(k, n)
    return {"policy": policy, "task": task, "stage": stage, "status": "ok", "error": None, "subtasks": 1, "k": k,
            "n": n, "success_rate": k / n, "ci_lo": lo, "ci_hi": hi, "task_progress": k / n if tp is None else tp,
            "converged": converged, "stop_step": 100, "step_cap": 400, "train_wall_s": 1.0, "curve": curve}


def test_ranking_by_mean_short_success_then_progress_then_order():
    rows = [_row("bc", "PushToMark", 3, 10), _row("bc", "MovePick", 3, 10),
            _row("act", "PushToMark", 6, 10), _row("act", "MovePick", 0, 10),
            _row("mimo", "PushToMark", 6, 10, tp=0.9), _row("mimo", "MovePick", 0, 10),
            _row("rise", "PushToMark", 10, 10), _row("rise", "MovePick", 0, 0, status="error"),
            _row("act", "Pick", 10, 10)]  # not a short rung: ignored
    ranking = B.rank_policies(rows, ["bc", "act", "mimo", "rise"], ["PushToMark", "MovePick"])
    # rise 0.5 (its failed cell counts as 0); mimo, bc, act 0.3: mimo by progress, then bc before act by order
    assert [r["policy"] for r in ranking] == ["rise", "mimo", "bc", "act"]
    assert ranking[0]["mean_success"] == pytest.approx(0.5)
    assert ranking[1]["mean_progress"] == pytest.approx((0.9 + 0.0) / 2)


def test_rollout_cap_is_the_ceiling_of_factor_times_mean_length():
    for lengths in ([64, 65], [70] * 3, [61, 66, 68, 64], [421], [1, 2]):
        mean = sum(lengths) / len(lengths)
        ref = math.ceil(Fraction(3, 2) * Fraction(sum(lengths), len(lengths)))  # exact arithmetic
        assert B.rollout_cap(mean) == ref
        assert B.rollout_cap(mean, 1.5, cap_max=40) == min(ref, 40)
    assert B.rollout_cap(64.2, 1.5) == 97
    with pytest.raises(ConfigError):
        B.rollout_cap(0.0)


def _episode(i, success, steps, done_steps):
    from wamlab.evaluate import EpisodeRecord

    done = [d is not None for d in done_steps]
    return EpisodeRecord(index=i, seed=100000 + i, success=success, progress=sum(done) / len(done), steps=steps,
                         subtasks_done=done, subtask_done_steps=list(done_steps))


def test_eval_fields_report_every_cap_from_one_set_of_rollouts():
    from wamlab.evaluate import EvalResult

    # expert mean 40 steps: caps 60 (1.5x) and 120 (3x); trials end at 50 (success), 90
    # (success), 120 (picked at 30, never placed) and 120 (nothing done)
    episodes = [_episode(0, True, 50, [20, 50]), _episode(1, True, 90, [70, 90]),
                _episode(2, False, 120, [30, None]), _episode(3, False, 120, [None, None])]
    ev = EvalResult(policy="act", task="PutInBowl", episodes=episodes, subtask_kinds=["pick", "place"],
                    subtask_names=["pick", "place"], max_steps=120, checkpoint="/x/checkpoints/best_00000100")
    cfg = B.BenchmarkConfig(rollout_factor=3.0, report_factors=(1.5,))
    f = cells.eval_fields(ev, 40.0, cfg)
    assert (f["k"], f["n"], f["rollout_cap"], f["checkpoint"]) == (2, 4, 120, "best_00000100")
    assert (f["ci_lo"], f["ci_hi"]) == wilson_interval(2, 4) and f["subtask_success"] == [0.75, 0.5]
    assert [(b["factor"], b["cap"], b["k"]) for b in f["by_cap"]] == [(1.5, 60, 1), (3.0, 120, 2)]
    short = f["by_cap"][0]
    assert short["subtask_success"] == [0.5, 0.25] and (short["ci_lo"], short["ci_hi"]) == wilson_interval(1, 4)
    assert short["task_progress"] == pytest.approx((1 + 0.5 + 0 + 0) / 4)
    assert f["success_steps"] == [50, 90] and f["by_cap"][-1]["success_rate"] == f["success_rate"]
    row = {"policy": "act", "task": "PutInBowl", "status": "ok", **f}
    flat = B.table(_results([row]))[0]
    assert (flat["k_1.5x"], flat["cap_1.5x"], flat["rate_1.5x"]) == (1, 60, 0.25) and "k_3x" not in flat


def test_report_factors_are_shorter_caps_and_old_records_had_none():
    with pytest.raises(ConfigError, match="report_factors"):
        B.BenchmarkConfig(rollout_factor=3.0, report_factors=(3.0,))
    with pytest.raises(ConfigError, match="report_factors"):
        B.BenchmarkConfig(report_factors=(1.5, 1.5))
    old = {k: v for k, v in B.BenchmarkConfig.full().to_dict().items() if k != "report_factors"}
    old["rollout_factor"] = 1.5  # a record written before report_factors existed
    back = B.BenchmarkConfig.from_dict(old)
    assert back.rollout_factor == 1.5 and back.report_factors == ()


def test_expert_mean_length_counts_each_episodes_frames():
    import pyarrow.parquet as pq

    root = ROOT / "data_samples" / "PushToMark-robot"
    ep = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet", columns=["episode_index"])
    counts = np.bincount(np.asarray(ep.column("episode_index")))
    assert B.expert_mean_length(root) == pytest.approx(float(counts[counts > 0].mean()), abs=1e-12)


def test_segment_seeds_skip_unreachable_starts_and_make_blocks():
    unreachable = {100002, 100003, 100007}
    seeds = cells._first_usable(lambda s: s not in unreachable, 6, 100000, 20, "t")
    assert seeds == [100000, 100001, 100004, 100005, 100006, 100008]
    assert cells._seed_blocks(seeds) == [(100000, 2), (100004, 3), (100008, 1)]
    assert [s for a, c in cells._seed_blocks(seeds) for s in range(a, a + c)] == seeds
    with pytest.raises(ConfigError, match="only 2 of seeds"):
        cells._first_usable(lambda s: s < 2, 3, 0, 5, "t")
    assert B.eval_seeds("PushToMark", 4, 100000) == [100000, 100001, 100002, 100003]
    assert B.eval_seeds("Move", 2, 7) == [7, 8]  # the first segment needs no fast-forward


# ----------------------------------------------------------------------------- verdicts


def test_threshold_verdict_uses_the_whole_interval():
    assert B.threshold_verdict(wilson_interval(30, 30), 0.8) == AGREES  # (0.886, 1)
    assert B.threshold_verdict(wilson_interval(10, 30), 0.8) == DISAGREES  # hi 0.51
    assert B.threshold_verdict(wilson_interval(24, 30), 0.8) == B.WITHIN_NOISE  # (0.63, 0.90)
    assert B.threshold_verdict((0.8, 0.9), 0.8) == AGREES and B.threshold_verdict((0.7, 0.79), 0.8) == DISAGREES


def _results(rows, *, wall_s=600.0, cfg=None, built=None):
    cfg = cfg or B.BenchmarkConfig.full()
    built = 3 * len(rows) if built is None else built  # a cold run: every cell's training and evaluation built
    return B.BenchmarkResults(config=cfg.to_dict(), rows=rows, wall_s=wall_s, cache={"hits": 0, "built": built})


def _by_what(cl):
    return {c.what: c for c in cl}


def _competent():
    rows = [_row(p, t, 30, 30) for p in ("act", "mimo") for t in ("PushToMark", "CloseCabinet", "PutInBowl")]
    rows += [_row(p, t, 29, 30) for p in ("being", "flomo", "last", "rise") for t in ("PushToMark", "MovePick")]
    rows += [_row("mimo", "MovePick", 28, 30)]
    rows += [_row("rise", t, 27, 30, stage="long") for t in ("Move", "Pick", "Place")]
    rows += [_row("being", "PickMovePlace", 20, 30, stage="long"), _row("rise", "MovePickMovePlace", 5, 30)]
    return rows


def test_claims_agree_on_a_competent_benchmark():
    cl = B.claims(_results(_competent()))
    assert all(c.verdict == AGREES for c in cl), [(c.what, c.ours, c.verdict) for c in cl if c.verdict != AGREES]
    by = _by_what(cl)
    assert "being on PickMovePlace" in by["best paper model on a rung of >= 3 subtasks"].ours
    assert by["act success on PushToMark"].ours == f"1.00 (30/30, [{wilson_interval(30, 30)[0]:.2f}, 1.00])"
    timing = [c for c in cl if c.timing]
    assert len(timing) == 1 and timing[0].ours == 10.0 and timing[0].unit == "min"
    assert not [c for c in B.claims(_results(_competent()), include_timing=False) if c.timing]
    warm = [c for c in B.claims(_results(_competent(), built=0)) if c.timing]  # a warm run says nothing
    assert warm[0].verdict == NOT_COMPARABLE
    other = B.BenchmarkConfig(steps=10)
    assert [c for c in B.claims(_results(_competent(), cfg=other)) if c.timing][0].verdict == NOT_COMPARABLE


def test_claims_disagree_when_the_targets_are_missed():
    rows = [r for r in _competent() if not (r["policy"] == "act" and r["task"] == "PushToMark")]
    rows = [r for r in rows if r["policy"] != "flomo" and r["task"] not in ("PickMovePlace", "MovePickMovePlace")]
    rows += [_row("act", "PushToMark", 10, 30), _row("flomo", "PushToMark", 2, 30, converged=False),
             _row("flomo", "MovePick", 15, 30), _row("flomo", "CloseCabinet", 0, 30),
             _row("flomo", "PutInBowl", 0, 30), _row("bc", "PutInBowl", 0, 0, status="error"),
             _row("being", "PickMovePlace", 1, 30, stage="long"), _row("rise", "MovePickMovePlace", 2, 30)]
    by = _by_what(B.claims(_results(rows, wall_s=90 * 60.0)))
    assert by["act success on PushToMark"].verdict == DISAGREES
    assert by["act success on CloseCabinet"].verdict == AGREES
    # flomo: 2/30, 15/30 ([0.33, 0.67] reaches 0.6), 0/30, 0/30 -> at most one rung can be >= 0.6
    assert by["flomo: short rungs at >= 0.60"].verdict == DISAGREES
    assert by["flomo: short rungs at >= 0.60"].ours.startswith("0 sure, 1 possible of 4")
    assert by["best paper model on a rung of >= 3 subtasks"].verdict == DISAGREES
    nc = by["cells whose training hit its step cap while still improving (not converged)"]
    assert nc.verdict == DISAGREES and "flomo/PushToMark" in nc.ours
    failed = by["cells that failed to run"]
    assert failed.verdict == DISAGREES and "bc/PutInBowl: ValueError: boom" in failed.ours
    timing = [c for c in by.values() if c.timing]
    assert timing[0].verdict == DISAGREES


def test_claims_within_noise_and_not_comparable():
    rows = [r for r in _competent() if not (r["policy"] == "mimo" and r["task"] == "PutInBowl")
            and r["policy"] not in ("last", "rise")]
    rows += [_row("mimo", "PutInBowl", 24, 30),  # [0.63, 0.90] straddles 0.8
             _row("last", "PushToMark", 18, 30), _row("last", "MovePick", 19, 30),  # both straddle 0.6
             _row("last", "CloseCabinet", 30, 30)]
    by = _by_what(B.claims(_results(rows)))
    assert by["mimo success on PutInBowl"].verdict == B.WITHIN_NOISE
    # one rung surely >= 0.6, two more possibly, two needed
    assert by["last: short rungs at >= 0.60"].verdict == B.WITHIN_NOISE
    assert by["last: short rungs at >= 0.60"].ours.startswith("1 sure, 3 possible of 3")
    assert by["rise: short rungs at >= 0.60"].verdict == NOT_COMPARABLE
    assert by["rise: short rungs at >= 0.60"].ours == "not run"
    assert by["rise success on segment Pick"].verdict == NOT_COMPARABLE
    empty = _by_what(B.claims(_results([_row("act", "PushToMark", 3, 3, converged=None)])))
    assert empty["mimo success on PushToMark"].ours == "not run"
    assert empty["best paper model on a rung of >= 3 subtasks"].verdict == NOT_COMPARABLE
    assert empty["cells whose training hit its step cap while still improving (not converged)"].verdict == NOT_COMPARABLE


def test_a_paper_model_missing_rungs_is_not_a_disagreement():
    # 0/30 on the only rung run, but three rungs were not run (or failed): they could still reach 0.6
    rows = [_row("being", "PushToMark", 0, 30), _row("being", "MovePick", 0, 0, status="error")]
    assert _by_what(B.claims(_results(rows)))["being: short rungs at >= 0.60"].verdict == NOT_COMPARABLE
    rows += [_row("being", t, 0, 30) for t in ("CloseCabinet", "PutInBowl")]  # now at most one rung can make it
    assert _by_what(B.claims(_results(rows)))["being: short rungs at >= 0.60"].verdict == DISAGREES


# ----------------------------------------------------------------------------- figures and numbers


def test_figures_write_heatmap_numbers_and_the_bench_record(tmp_path):
    curve = [{"step": 50, "train_loss": 1.0, "val_loss": 0.9}, {"step": 100, "train_loss": 0.5, "val_loss": 0.6}]
    rows = [_row("act", "PushToMark", 7, 10, curve=curve), _row("bc", "PushToMark", 0, 10, converged=False),
            _row("act", "Move", 4, 10, stage="long"), _row("bc", "Move", 0, 0, status="error")]
    cfg = B.BenchmarkConfig(policies=("act", "bc"), short_tasks=("PushToMark",), long_tasks=("Move",), top_k=1)
    res = B.BenchmarkResults(config=cfg.to_dict(), rows=rows, ranking=[{"policy": "act", "mean_success": 0.7,
                                                                        "mean_progress": 0.7}], promoted=["act"],
                             wall_s=12.0, cache={"hits": 1, "built": 2})
    again = B.BenchmarkResults.from_dict(json.loads(json.dumps(res.to_dict())))
    assert again.to_dict() == res.to_dict()
    assert res.tasks == ["PushToMark", "Move"] and res.policies == ["act", "bc"] and len(res.errors) == 1
    out = B.figures(res, tmp_path / "fig", bench_dir=tmp_path / "bench")
    assert out["heatmap"].name == "policy_task_success.png" and out["heatmap"].stat().st_size > 1000
    assert out["curves"].name == "learning_curves.png"
    with open(tmp_path / "fig" / "policies.csv", newline="") as f:
        got = list(csv.DictReader(f))
    want = B.table(res)
    assert [(r["policy"], r["task"]) for r in got] == [(r["policy"], r["task"]) for r in want] == [
        ("act", "PushToMark"), ("act", "Move"), ("bc", "PushToMark"), ("bc", "Move")]
    for g, w in zip(got, want):
        for key in ("k", "n", "ci_lo", "ci_hi", "success_rate"):
            assert (g[key] == "" and w[key] is None) or float(g[key]) == pytest.approx(w[key], abs=0, rel=1e-15)
    curves = json.loads((tmp_path / "fig" / "learning_curves.json").read_text())
    assert curves["act/PushToMark"] == curve and curves["bc/PushToMark"] is None
    record = json.loads((tmp_path / "bench" / "policies.json").read_text())
    assert record["suite"] == "policies" and record["quick"] is False and "environment" in record
    assert record["results"]["cells"] == json.loads(json.dumps(want))
    figs = json.loads((tmp_path / "fig" / "figures.json").read_text())
    assert "Wilson" in figs["policy_task_success"]["caption"]


def test_bench_suite_is_registered():
    import importlib

    from wamlab import bench
    from wamlab.studies.benchmark import report

    assert bench._SUITE_MODULES["policies"] == "wamlab.studies.benchmark.report"
    importlib.import_module(bench._SUITE_MODULES["policies"])
    assert bench.SUITES["policies"] is report.bench_policies is B.bench_policies


# ----------------------------------------------------------------------------- a real run


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("WAMLAB_FRESH", raising=False)
    cache.STATS.reset()
    yield tmp_path / "cache"
    cache.STATS.reset()


@pytest.mark.slow
def test_a_tiny_benchmark_runs_end_to_end_and_resumes_from_the_cache(tmp_cache):
    from wamlab.data.collect import read_collection
    from wamlab.evaluate import EvalResult

    cfg = B.BenchmarkConfig(policies=("bc",), short_tasks=("PushToMark",), long_tasks=(), top_k=0, own_tasks={},
                            n_demos=2, n_trials=2, steps=2, rollout_cap_max=6, workers=1)
    res = B.run(cfg, progress=False)
    (row,) = res.rows
    assert row["status"] == "ok", row["error"]
    data = B.dataset("PushToMark", cfg)
    lengths = [e["length"] for e in read_collection(data)["episodes"]]
    assert row["demos"] == 2 and row["expert_mean_length"] == pytest.approx(sum(lengths) / 2)
    assert row["rollout_cap"] == min(math.ceil(cfg.rollout_factor * sum(lengths) / 2), 6)
    assert [b["cap"] for b in row["by_cap"]] == [min(math.ceil(f * sum(lengths) / 2), 6)
                                                 for f in (*cfg.report_factors, cfg.rollout_factor)]
    assert row["run"].startswith("bench/runs/bc/") and (tmp_cache / "artifacts" / row["run"]).is_dir()
    assert row["n"] == 2 and row["eval_seed_first"] == cfg.eval_seed and row["stop_step"] == 2
    ev_dirs = list((tmp_cache / "artifacts" / "bench" / "evals").glob("*/result.json"))
    (ev,) = [EvalResult.from_dict(json.loads(p.read_text())) for p in ev_dirs]
    assert [e.seed for e in ev.episodes] == [cfg.eval_seed, cfg.eval_seed + 1]
    assert row["k"] == sum(e.success for e in ev.episodes) and (row["ci_lo"], row["ci_hi"]) == wilson_interval(
        row["k"], 2)
    assert all(e.steps <= row["rollout_cap"] for e in ev.episodes)
    assert res.cache["built"] >= 3  # dataset, run, evaluation
    again = B.run(cfg, progress=False)
    assert again.cache["built"] == 0 and again.cache["hits"] >= 3
    strip = lambda r: {k: v for k, v in r.items() if not k.endswith("wall_s")}  # noqa: E731
    assert [strip(r) for r in again.rows] == [strip(r) for r in res.rows]


@pytest.mark.slow
def test_a_cell_with_a_choice_tests_the_checkpoint_its_validation_rollouts_chose(tmp_cache):
    from wamlab.evaluate import EvalResult

    cfg = B.BenchmarkConfig(policies=("bc",), short_tasks=("PushToMark",), long_tasks=(), top_k=0, own_tasks={},
                            n_demos=2, n_trials=2, steps=4, rollout_cap_max=6, workers=1,
                            train_overrides=("eval_every=2",), select_trials=2, select_every=2)
    assert cfg.overrides_for("bc")[-2:] == ("save_every=2", "keep_checkpoints=0")
    (row,) = B.run(cfg, progress=False).rows
    assert row["status"] == "ok", row["error"]
    steps = [s["step"] for s in row["selection"]]
    assert steps == [2, 4] and row["select_trials"] == 2 and row["select_seed_first"] == cfg.select_seed
    chosen = min(row["selection"], key=lambda s: (-s["k"], -s["task_progress"], s["val_loss"], s["step"]))
    assert row["selected_step"] == chosen["step"] and row["checkpoint"] == chosen["checkpoint"]
    evals = [EvalResult.from_dict(json.loads(p.read_text()))
             for p in (tmp_cache / "artifacts" / "bench" / "evals").glob("*/result.json")]
    val = [e for e in evals if e.episodes[0].seed == cfg.select_seed]
    test = [e for e in evals if e.episodes[0].seed == cfg.eval_seed]
    assert len(val) == 2 and {len(e.episodes) for e in val} == {2}
    # the chosen checkpoint and the best-loss one on the same test seeds; one set of rollouts when they are the
    # same weights (the best-loss checkpoint of the chosen step)
    same = int(row["by_loss"]["checkpoint"][len("best_"):]) == row["selected_step"]
    assert len(test) == (1 if same else 2)
    assert row["by_loss"]["checkpoint"].startswith("best_") and row["by_loss"]["n"] == 2
    flat = B.table(B.BenchmarkResults.from_dict(B.run(cfg, progress=False).to_dict()))[0]
    assert flat["selected_step"] == row["selected_step"] and flat["k_by_loss"] == row["by_loss"]["k"]


@pytest.mark.slow
def test_eval_overrides_reach_every_rollout_of_a_cell_and_a_reevaluation(tmp_cache, monkeypatch):
    from wamlab.studies.benchmark import cells
    from wamlab.studies.benchmark.reevaluate import reevaluate

    calls = []
    real_evaluate = cells.evaluate

    def recording_evaluate(*args, **kwargs):
        calls.append(kwargs.get("config_overrides"))
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(cells, "evaluate", recording_evaluate)
    replan = {"n_action_steps": 1}
    cfg = B.BenchmarkConfig(policies=("bc",), short_tasks=("PushToMark",), long_tasks=(), top_k=0, own_tasks={},
                            n_demos=2, n_trials=2, steps=4, rollout_cap_max=6, workers=1,
                            train_overrides=("eval_every=2",), select_trials=2, select_every=2,
                            eval_overrides={"bc": replan})
    res = B.run(cfg, progress=False)
    (row,) = res.rows
    assert row["status"] == "ok", row["error"]
    assert row["eval_overrides"] == replan
    assert calls and all(c == replan for c in calls)  # validation and test rollouts alike
    calls.clear()
    again = reevaluate(res, eval_overrides={}, progress=False)
    (back,) = again.rows
    assert calls and all(c is None for c in calls)  # the preset's execution: new rollouts, keyed apart
    assert back["eval_overrides"] == {} and back["checkpoint"] == row["checkpoint"]
    assert back["selection"] == row["selection"] and back["by_loss"]["checkpoint"] == row["by_loss"]["checkpoint"]
    assert again.cfg.eval_overrides == {}


def test_a_restricted_run_judges_the_paper_models_against_the_whole_ladder():
    # a run of one rung only: 18/30 there, the other three rungs of the ladder never run
    part = B.BenchmarkConfig.full().restricted(["PushToMark"])
    rows = [_row("flomo", "PushToMark", 18, 30), _row("being", "PushToMark", 0, 30)]
    by = _by_what(B.claims(_results(rows, cfg=part)))
    assert by["flomo: short rungs at >= 0.60"].verdict == NOT_COMPARABLE
    assert by["being: short rungs at >= 0.60"].verdict == NOT_COMPARABLE
    # the same rows with every other rung run and failed badly disagree
    rows += [_row(p, t, 0, 30) for p in ("flomo", "being") for t in ("CloseCabinet", "PutInBowl", "MovePick")]
    by = _by_what(B.claims(_results(rows, cfg=part)))
    assert by["flomo: short rungs at >= 0.60"].verdict == DISAGREES


def test_summary_markdown_names_each_tasks_best_cell_with_its_shorter_caps():
    by_cap = [{"factor": 1.5, "cap": 97, "k": 20, "n": 30}, {"factor": 3.0, "cap": 194, "k": 25, "n": 30}]
    rows = [{**_row("act", "PushToMark", 25, 30), "rollout_cap": 194, "demos": 50, "by_cap": by_cap},
            {**_row("bc", "PushToMark", 3, 30), "rollout_cap": 194, "demos": 50, "converged": False},
            _row("bc", "Move", 0, 0, status="error")]
    text = B.summary_markdown(_results(rows))
    lo, hi = wilson_interval(25, 30)
    assert text.startswith(f"* **PushToMark**: best act with 25/30 (0.83, interval [{lo:.2f}, {hi:.2f}]) within "
                           "the rollout cap of 194 steps; 20/30 within 97 steps (1.5x), 50 demos")
    assert "Failed cells: bc/Move." in text and "Not converged: bc/PushToMark." in text
    cut = {**rows[0], "rollout_cap": 97, "k": 20, "success_rate": 20 / 30, "by_cap": by_cap[:1], "measured_cap": 194,
           "measured_k": 25}
    assert "; 25/30 within 194 steps, as far as its trials ran, 50 demos" in B.summary_markdown(_results([cut]))
    assert "same demonstrations" not in text
    apart = [{**rows[0], "expert_mean_length": 64.5}, {**rows[1], "expert_mean_length": 64.54}]
    assert ("* **PushToMark**: the cells did not all train on the same demonstrations (expert mean length 64.5 for "
            "act; 64.54 for bc)") in B.summary_markdown(_results(apart))


def _chosen_row(policy, task, k, by_loss_k, step=1500):
    sel = [{"checkpoint": f"step_{s:08d}", "step": s, "val_loss": 1.0 / s, "k": kk, "n": 10, "task_progress": kk / 10}
           for s, kk in ((500, 1), (1000, 4), (1500, 6), (2000, 3))]
    lo, hi = wilson_interval(by_loss_k, 30)
    return {**_row(policy, task, k, 30), "rollout_cap": 259, "demos": 50, "selection": sel, "selected_step": step,
            "select_trials": 10,
            "best_step": 2000, "by_loss": {"checkpoint": "best_00002000", "k": by_loss_k, "n": 30, "ci_lo": lo,
                                           "ci_hi": hi}}


def test_summary_and_figures_report_the_checkpoint_choice_beside_the_best_loss_one(tmp_path):
    rows = [_chosen_row("act", "CloseCabinet", 16, 1), _chosen_row("mimo", "CloseCabinet", 5, 8),
            _chosen_row("act", "PutInBowl", 9, 9)]
    res = _results(rows)
    text = B.summary_markdown(res)
    assert ("* **Checkpoint choice**: in 1 of 3 cells the checkpoint chosen by validation rollouts did better on the "
            "test seeds than the best-loss checkpoint, in 1 worse (act/CloseCabinet 16/30 at step 1500 against "
            "1/30; mimo/CloseCabinet 5/30 at step 1500 against 8/30; act/PutInBowl 9/30 at step 1500 against "
            "9/30)") in text
    flat = {(r["policy"], r["task"]): r for r in B.table(res)}
    assert flat["act", "CloseCabinet"]["k_by_loss"] == 1 and flat["act", "CloseCabinet"]["selected_step"] == 1500
    out = B.figures(res, tmp_path / "fig")
    assert out["choice"].name == "checkpoint_choice.png" and out["choice"].stat().st_size > 1000
    caption = json.loads((tmp_path / "fig" / "figures.json").read_text())["checkpoint_choice"]["caption"]
    assert "10 validation seeds" in caption and "30 other seeds" in caption
    assert "choice" not in B.figures(_results([_row("act", "PushToMark", 3, 30)]), tmp_path / "plain")


def _caps(*entries):
    return [{"factor": f, "cap": c, "k": k, "n": 30, "ci_lo": wilson_interval(k, 30)[0],
             "ci_hi": wilson_interval(k, 30)[1]} for f, c, k in entries]


def test_cells_run_under_two_budgets_are_compared_side_by_side_at_the_shorter_cap():
    earlier_cfg = dataclasses.replace(B.BenchmarkConfig.full(), steps=2000, select_trials=0, rollout_factor=1.5,
                                      report_factors=())
    earlier = _results([{**_row("act", "CloseCabinet", 12, 30), "rollout_cap": 130, "by_cap": _caps((1.5, 130, 12))},
                        {**_row("act", "PushToMark", 18, 30), "rollout_cap": 97, "by_cap": _caps((1.5, 97, 18))}],
                       cfg=earlier_cfg)
    chosen = {**_chosen_row("act", "CloseCabinet", 19, 12), "by_cap": _caps((1.5, 130, 17), (3.0, 259, 19))}
    chosen["by_loss"]["by_cap"] = _caps((1.5, 130, 10), (3.0, 259, 12))
    now = _results([chosen, _chosen_row("mimo", "CloseCabinet", 5, 8)])
    (row,) = B.compare_budgets(now, earlier)
    assert (row["policy"], row["task"], row["factor"]) == ("act", "CloseCabinet", 1.5)
    assert (row["earlier_k"], row["earlier_cap"], row["k"], row["cap"], row["k_by_loss"]) == (12, 130, 17, 130, 10)
    assert (row["k_full_cap"], row["full_cap"], row["selected_step"]) == (19, 259, 1500)
    assert row["earlier_budget"] == "2000-step cap, best-loss checkpoint"
    assert row["budget"] == "4000-step cap, checkpoint chosen by 10 validation rollouts"
    assert (row["ci_lo"], row["ci_hi"]) == wilson_interval(17, 30)


def _full_config_changes():
    """``(policy, its cpu config, the config changes of the full benchmark's overrides)``
    for every policy, through ``wamlab train``'s ``--set`` parsing."""
    import dataclasses

    from wamlab.policy import make_config
    from wamlab.train import TrainConfig
    from wamlab.train_entry import parse_overrides

    full = B.BenchmarkConfig.full()
    train_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for p in full.policies:
        cfg = make_config(p, "cpu")
        fields = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
        yield p, cfg, parse_overrides(full.overrides_for(p), fields, train_fields)[0]


def test_the_full_benchmark_gives_every_policy_with_an_instruction_input_the_instruction():
    """PutInBowl names its target only in the instruction: a policy that could read it must."""
    for p, cfg, changes in _full_config_changes():
        text = dataclasses.replace(cfg, **changes).__dict__.get("text_encoder")
        assert not hasattr(cfg, "text_encoder") or text is not None, p
        assert (p in B.INSTRUCTION_ON_REQUEST) == (changes.get("text_encoder") is not None), p


def test_the_full_benchmark_hides_the_base_velocity_where_measured_and_a_part_with_set_matches_it():
    """ACT trains without the base velocity; a part that adds the same override with
    ``bench_part.py --set`` has the full run's cells (same overrides, in the same order)."""
    for p, _, changes in _full_config_changes():
        assert (changes.get("hidden_state") == ("base_lin_vel", "base_ang_vel")) == (p in B.BASE_VELOCITY_HIDDEN), p
    full = B.BenchmarkConfig.full()
    plain = dataclasses.replace(full, policy_overrides={p: tuple(x for x in v if x != B.HIDDEN_STATE_OVERRIDE)
                                                        for p, v in full.policy_overrides.items()})
    part = plain.restricted(["CloseCabinet"], ["act"])
    with_set = dataclasses.replace(part, policy_overrides={"act": (*part.policy_overrides["act"],
                                                                   B.HIDDEN_STATE_OVERRIDE)})
    assert with_set.overrides_for("act") == full.restricted(["CloseCabinet"], ["act"]).overrides_for("act")
