"""FLOMO Fig. 4 study: inverse-dynamics probes on nested data fractions (and the cached pipeline)."""

import math

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.models.flomo.config import (
    FlomoConfig,
)
from wamlab.models.flomo.data import WeightedStepSampler
from wamlab.studies import id_scaling as I
from wamlab.studies.flomo_pipeline import action_normalizer, train_policy

pytestmark = pytest.mark.usefixtures("one_thread")


def test_subsets_are_nested_deterministic_and_sized():
    n = 250
    small, mid, full = (I.subset(n, f, seed=3) for f in (0.01, 0.1, 1.0))
    assert len(small) == math.ceil(2.5) and len(mid) == 25 and full == list(range(n))
    assert set(small) <= set(mid) <= set(full)
    assert I.subset(n, 0.1, seed=3) == mid and I.subset(n, 0.1, seed=4) != mid
    with pytest.raises(ValueError, match="fraction"):
        I.subset(n, 0.0, 0)


def test_repeat_dataset():
    r = I.Repeat(list("abc"), 8)
    assert len(r) == 8 and [r[i] for i in range(8)] == list("abcabcab")
    assert len(I.Repeat(list("abc"), 2)) == 3


def test_heldout_error_is_fixed_by_its_seed(latent_windows):
    torch.manual_seed(0)
    p = I.FlomoPolicy(FlomoConfig.from_preset("test", id_probe="video", lambda_action=1.0, device="cpu"))
    torch.nn.init.normal_(p.net.action_out.weight, std=0.1)
    batch = latent_windows(8, 4, 3, episodes_apart=False).batch()
    e1 = I.heldout_action_error(p, batch, draws=3, seed=5)
    assert e1 == I.heldout_action_error(p, batch, draws=3, seed=5)
    assert e1 != I.heldout_action_error(p, batch, draws=3, seed=6)


def test_summarise_gap():
    rows = [{"condition": c, "fraction": f, "min_error": v}
            for c, f, v in (("flow", 0.01, 0.06), ("flow", 0.01, 0.058), ("video", 0.01, 0.074),
                            ("video", 0.01, 0.076), ("flow", 1.0, 0.02), ("video", 1.0, 0.0202))]
    out = I.summarise(rows)
    assert out["per_condition"]["flow"]["0.01"]["mean"] == pytest.approx(0.059)
    assert out["per_condition"]["flow"]["0.01"]["std"] == pytest.approx(0.001)
    assert out["gap"]["0.01"]["relative_gap"] == pytest.approx(1 - 0.059 / 0.075)
    assert out["gap"]["1.0"]["flow_better"] is True


def test_weighted_step_sampler_hits_source_weights_and_is_deterministic():
    sources = ["robot"] * 90 + ["human"] * 10
    s = WeightedStepSampler(sources, {"robot": 0.3, "human": 0.7}, seed=1)
    idx = [i for step in range(200) for i in s.batch_indices(step, 32)]
    share = np.mean([sources[i] == "human" for i in idx])
    assert abs(share - 0.7) < 0.03
    assert s.batch_indices(5, 32) == WeightedStepSampler(sources, {"robot": 0.3, "human": 0.7}, 1).batch_indices(5, 32)
    only = WeightedStepSampler(sources, {"robot": 1.0}, seed=1)
    assert all(sources[i] == "robot" for i in only.batch_indices(0, 64))
    with pytest.raises(ValueError, match="no windows"):
        WeightedStepSampler(sources, {"play": 1.0})


def test_train_policy_is_cached_and_reuses_the_checkpoint(tmp_path, monkeypatch, latent_windows):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path))
    from wamlab import cache

    w = latent_windows(8, 4, 3, episodes_apart=False)
    norm = action_normalizer(w)
    cfg = FlomoConfig.from_preset("test", variant="flomo", device="cpu")
    kw = dict(steps=4, seed=0, data_key={"synthetic": 1}, batch_size=4, weights={"robot": 0.5, "human": 0.5},
              normalizer=norm, eval_every=2, eval_fn=lambda p: 1.0, tag="t")
    before = len(cache.STATS.misses)
    p1, rec1 = train_policy(cfg, w, **kw)
    assert len(cache.STATS.misses) == before + 1 and [c["step"] for c in rec1["curve"]] == [2, 4]
    p2, rec2 = train_policy(cfg, w, **kw)
    assert rec2["key"] == rec1["key"] and len(cache.STATS.misses) == before + 1
    for (k, a), (_, b) in zip(p1.state_dict().items(), p2.state_dict().items()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    # the normalizer's quantile range maps the robot actions into about [-1, 1]
    a = norm.normalize({keys.ACTION: w.tensors[keys.ACTION][:8]})[keys.ACTION]
    assert float((a.abs() <= 1.0).float().mean()) > 0.9


# ---- the study's configs, its quick path, the log-log fit and the intervals over seeds

import dataclasses  # noqa: E402

from wamlab.errors import ConfigError  # noqa: E402
from wamlab.metrics import seed_interval  # noqa: E402
from wamlab.studies.flomo_pipeline import DataConfig, Source  # noqa: E402


def test_full_config_has_the_scale_the_question_needs():
    full = I.StudyConfig.full()
    assert full == I.full_config() and I.quick_config() == I.StudyConfig.quick()
    assert full.fractions[0] == 0.01 and full.fractions[-1] == 1.0
    assert set(I.PAPER_FRACTIONS) <= set(full.fractions) and len(full.fractions) >= 5
    assert len(full.seeds) >= 5 and full.conditions == ("flow", "video")
    assert (full.eval_every, full.patience, full.min_delta) == (100, 5, 0.01)  # the policy benchmark's plateau
    assert full.min_windows == 20
    # 1 % of the training windows: at least 20 (a synthetic count), else a one-line error naming the field
    assert I.window_counts(full, 2000) == {0.01: 20, 0.03: 60, 0.1: 200, 0.3: 600, 1.0: 2000}
    assert I.window_counts(full, 1901)[0.01] == 20
    with pytest.raises(ConfigError, match=r"^StudyConfig\.data: 1 % of its 1900 training windows is 19, fewer "
                                          r"than min_windows=20") as err:
        I.window_counts(full, 1900)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(("field", "value"), [
    ("fractions", (0.1, 0.01)), ("fractions", (0.0, 1.0)), ("fractions", ()), ("conditions", ("rgb",)),
    ("seeds", (1, 1)), ("max_steps", 0), ("eval_every", 9), ("patience", 0), ("held_out", 0.0), ("draws", 0),
    ("min_windows", 0), ("min_delta", 1.0), ("lr", -1.0),
])
def test_a_bad_field_is_named_in_one_line(field, value):
    with pytest.raises(ConfigError, match=rf"^StudyConfig\.{field} ") as err:
        dataclasses.replace(I.StudyConfig.quick(), **{field: value})
    assert "\n" not in str(err.value)


def test_the_quick_path_records_the_curve_and_the_stop_step(tmp_path, monkeypatch, latent_windows):
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path))
    data = DataConfig(sources=(Source("robot", "PutInBowl", 4),), flow_frames=(5, 15))
    cfg = dataclasses.replace(I.StudyConfig.quick(), data=data, preset="test", seeds=(0, 1), held_out=0.25,
                              batch_size=4, draws=2)
    rows = I.run_on_windows(cfg, latent_windows(16))
    assert [(r["condition"], r["fraction"], r["seed"]) for r in rows] == [
        (c, f, s) for c in ("flow", "video") for f in (0.1, 1.0) for s in (0, 1)]
    for r in rows:
        assert r["n_train_windows"] == {0.1: 2, 1.0: 12}[r["fraction"]] and r["n_test_windows"] == 4
        assert r["step_cap"] == cfg.max_steps and 0 < r["stop_step"] <= cfg.max_steps
        assert [c["step"] for c in r["curve"]] == list(range(cfg.eval_every, r["stop_step"] + 1, cfg.eval_every))
        assert r["min_error"] == min(c["val_loss"] for c in r["curve"]) and r["final_error"] == r["curve"][-1]["val_loss"]
        assert r["best_step"] in [c["step"] for c in r["curve"]]
        assert r["stop_reason"] in ("plateau", "max_steps")
        assert r["converged"] is True if r["stop_reason"] == "plateau" else r["converged"] in (True, False)
    again = I.run_on_windows(cfg, latent_windows(16))  # every run comes from the cache
    assert [r["min_error"] for r in again] == [r["min_error"] for r in rows]
    summary = I.summarise(rows)
    assert set(summary["fit"]) == {"flow", "video", "video_minus_flow"}
    assert summary["per_condition"]["flow"]["0.1"]["n"] == 2 and summary["interval"]["level"] == 0.95


def test_probes_trained_in_two_workers_equal_probes_trained_here(tmp_path, monkeypatch, latent_windows):
    data = DataConfig(sources=(Source("robot", "PutInBowl", 4),), flow_frames=(5, 15))
    cfg = dataclasses.replace(I.StudyConfig.quick(), data=data, preset="test", seeds=(0, 1), held_out=0.25,
                              batch_size=4, conditions=("flow",))
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "here"))
    here = I.run_on_windows(cfg, latent_windows(16))
    monkeypatch.setenv("WAMLAB_CACHE", str(tmp_path / "workers"))  # nothing cached: the workers train
    in_workers = I.run_on_windows(dataclasses.replace(cfg, workers=2), latent_windows(16))
    assert [(r["fraction"], r["seed"], r["stop_step"], r["min_error"]) for r in in_workers] == [
        (r["fraction"], r["seed"], r["stop_step"], r["min_error"]) for r in here]


def test_loglog_fit_recovers_the_exponent_of_an_exact_power_law():
    n = np.array([20, 60, 200, 600, 2000])
    err = 3.0 * n ** -0.35
    slope, intercept = I.loglog_fit(n, err)
    assert slope == pytest.approx(-0.35, abs=1e-12) and intercept == pytest.approx(np.log(3.0), abs=1e-12)
    np.testing.assert_allclose((slope, intercept), np.polyfit(np.log(n), np.log(err), 1))
    with pytest.raises(ValueError, match="two distinct"):
        I.loglog_fit([20, 20], [0.1, 0.2])


def test_seed_interval_is_the_student_t_interval_and_has_zero_width_over_identical_seeds():
    same = seed_interval([0.4] * 5)
    assert same["lo"] == same["hi"] == same["mean"] == pytest.approx(0.4)
    iv = seed_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    t_975_df4 = 2.7764451051977987  # Student t, 97.5th percentile, 4 degrees of freedom
    half = t_975_df4 * np.std([1, 2, 3, 4, 5], ddof=1) / np.sqrt(5)
    assert (iv["mean"], iv["n"]) == (3.0, 5) and iv["std"] == pytest.approx(np.sqrt(2.0))
    assert (iv["lo"], iv["hi"]) == pytest.approx((3.0 - half, 3.0 + half))
    one = seed_interval([0.7])
    assert one["lo"] is None and one["hi"] is None and one["mean"] == 0.7


def test_summarise_fits_each_seed_and_pairs_the_signals_by_seed():
    rows = []
    for seed in range(3):
        for f, n in ((0.01, 20), (0.1, 200), (1.0, 2000)):
            for cond, exponent in (("flow", -0.2), ("video", -0.3)):
                rows.append({"condition": cond, "fraction": f, "seed": seed, "n_train_windows": n,
                             "min_error": (1 + 0.1 * seed) * n ** exponent})
    out = I.summarise(rows)
    assert out["fit"]["flow"]["slope"]["mean"] == pytest.approx(-0.2)
    assert out["fit"]["video"]["slope"]["lo"] == pytest.approx(-0.3)  # every seed has the same slope
    assert out["fit"]["video_minus_flow"]["mean"] == pytest.approx(-0.1)
    gap = out["gap"]["0.01"]["paired"]  # 1 - flow / video is the same for every seed
    assert gap["lo"] == pytest.approx(gap["hi"]) == pytest.approx(1 - 20 ** -0.2 / 20 ** -0.3)


def _plateau_rows(seeds=3):
    rows = []
    for seed in range(seeds):
        for f, n in ((0.01, 20), (0.1, 200), (1.0, 2000)):
            for cond, exponent in (("flow", -0.2), ("video", -0.3)):
                err = (1 + 0.05 * seed) * n ** exponent
                curve = [{"step": s, "train_loss": 1.0, "val_loss": err * (1 + 1 / s)} for s in (100, 200, 300)]
                rows.append({"condition": cond, "fraction": f, "seed": seed, "n_train_windows": n,
                             "min_error": err, "best_step": 300, "stop_step": 300, "converged": seed != 1,
                             "curve": curve})
    return rows


def test_the_figures_draw_the_fit_the_intervals_and_the_curves():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from wamlab.studies.plots.id_scaling import plot_id_curves, plot_id_scaling
    from wamlab.viz.save import figure_caption

    fig = plot_id_scaling(_plateau_rows())
    left, right = fig.axes[:2]
    labels = [t.get_text() for t in left.get_legend().get_texts()]
    assert labels[0].endswith("slope -0.20 [-0.20, -0.20]") and labels[1].endswith("slope -0.30 [-0.30, -0.30]")
    assert len(left.containers) == 2 and len(right.containers) == 1  # error bars: two signals, one gap
    assert "95 % Student-t interval over 3 seeds" in figure_caption(fig)
    curves = plot_id_curves(_plateau_rows())
    assert len(curves.axes) == 2 and len(curves.axes[0].get_lines()) == 9  # 3 fractions x 3 seeds
    plt.close("all")
