"""Stats: per-feature values match numpy; aggregation is exact for min/max/mean/std/count."""

from __future__ import annotations

import numpy as np
import pytest

from wamlab import keys
from wamlab.data import FeatureSpec, WamDataset, aggregate_stats, feature_stats
from wamlab.data.stats import (
    QUANTILES,
    QuantileAccumulator,
    image_sample_indices,
    stats_from_json,
    stats_to_json,
)

from .conftest import write_dataset

QS = list(QUANTILES.values())


def _numpy_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    x = x.astype(np.float64)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    for name, q in QUANTILES.items():
        out[name] = np.quantile(x, q, axis=0)
    return out


def test_feature_stats_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((200, 3, 2)).astype(np.float32)
    s = feature_stats(x, FeatureSpec("float32", (3, 2)))
    for k, v in _numpy_stats(x).items():
        np.testing.assert_allclose(s[k], v, rtol=1e-12, atol=1e-12, err_msg=k)
    assert s["count"].tolist() == [200]
    sc = feature_stats(np.arange(10), FeatureSpec.scalar("int64"))
    assert sc["mean"].shape == (1,) and sc["mean"][0] == 4.5


def test_image_stats_per_channel_from_deterministic_subsample():
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (300, 4, 5, 3)).astype(np.uint8)
    spec = FeatureSpec.image(4, 5)
    s = feature_stats(frames, spec)
    idx = image_sample_indices(300)
    assert len(idx) == 100 and idx[0] == 0 and idx[-1] == 299
    px = frames[idx].reshape(-1, 3) / 255.0
    assert s["mean"].shape == (3, 1, 1) and s["count"].tolist() == [100]
    np.testing.assert_allclose(s["mean"].reshape(3), px.mean(0), rtol=1e-12)
    np.testing.assert_allclose(s["q99"].reshape(3), np.quantile(px, 0.99, axis=0), rtol=1e-12)
    d = feature_stats(np.full((5, 2, 2), 1500, np.uint16), FeatureSpec.depth(2, 2))
    assert d["mean"].shape == (1, 1, 1) and d["mean"].item() == pytest.approx(1.5)


def test_aggregate_is_exact_for_moments():
    rng = np.random.default_rng(2)
    parts = [rng.normal(i, 1 + i, (n, 4)) for i, n in enumerate((3, 50, 17, 1))]
    spec = FeatureSpec.vector(4, "float64")
    agg = aggregate_stats([{"x": feature_stats(p, spec)} for p in parts])["x"]
    allx = np.concatenate(parts)
    ref = _numpy_stats(allx)
    for k in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(agg[k], ref[k], rtol=1e-10, err_msg=k)
    assert agg["count"].tolist() == [71]
    # quantiles: count-weighted mean of the parts' quantiles (documented approximation)
    w = np.array([3, 50, 17, 1]) / 71
    want = sum(wi * np.quantile(p, 0.5, axis=0) for wi, p in zip(w, parts))
    np.testing.assert_allclose(agg["q50"], want, rtol=1e-12)


def test_dataset_stats_match_numpy_on_all_data(base_dataset):
    root, episodes = base_dataset
    ds = WamDataset(root)
    for k in (keys.ACTION, keys.OBS_STATE, keys.OBS_TRACKS, "observation.scalar", keys.SUBTASK_INDEX):
        data = np.concatenate([ds.episode(i, [k])[k] for i in range(ds.num_episodes)])
        ref = _numpy_stats(data.reshape(len(data), -1))
        st = ds.stats[k]
        for s, v in ref.items():
            np.testing.assert_allclose(st[s].reshape(-1), v, rtol=1e-6, atol=1e-6, err_msg=f"{k} {s}")
        assert st["count"].tolist() == [15]
    # images: over each episode's sampled frames (every frame here: T < 100)
    px = np.concatenate([e["observation.images.head"].reshape(-1, 3) for e in episodes]) / 255.0
    st = ds.stats["observation.images.head"]
    np.testing.assert_allclose(st["mean"].reshape(3), px.mean(0), rtol=1e-9)
    np.testing.assert_allclose(st["std"].reshape(3), px.std(0), rtol=1e-9)
    np.testing.assert_allclose(st["q10"].reshape(3), np.quantile(px, 0.1, axis=0), rtol=1e-9)
    ts = np.concatenate([np.arange(n) / 10 for n in (5, 7, 3)])
    np.testing.assert_allclose(ds.stats[keys.TIMESTAMP]["max"], [0.6], rtol=1e-6)
    np.testing.assert_allclose(ds.stats[keys.TIMESTAMP]["q50"], [np.quantile(ts, 0.5)], rtol=1e-6)


def test_quantile_accumulator_stride_and_json_round_trip():
    spec = FeatureSpec.vector(2, "float64")
    assert QuantileAccumulator.stride_for(100, 2, budget=1000) == 1
    assert QuantileAccumulator.stride_for(1000, 2, budget=1000) == 2
    acc = QuantileAccumulator(spec, stride=2)
    x = np.arange(20, dtype=np.float64).reshape(10, 2)
    acc.add(x)
    np.testing.assert_allclose(acc.quantiles()["q50"], np.quantile(x[::2], 0.5, axis=0))
    st = {"a": feature_stats(x, spec), "b": {"mean": np.array([np.nan]), "count": np.array([3])}}
    back = stats_from_json(stats_to_json(st))
    np.testing.assert_allclose(back["a"]["q90"], st["a"]["q90"])
    assert np.isnan(back["b"]["mean"][0]) and back["b"]["count"].dtype == np.int64


def test_constant_feature_has_zero_std(tmp_path):
    from wamlab.data import DatasetWriter

    w = DatasetWriter(tmp_path / "ds", 10, {"action": FeatureSpec.vector(2)})
    w.add_episode({"action": np.ones((4, 2))}, "t")
    w.add_episode({"action": np.ones((3, 2))}, "t")
    w.finalize()
    st = WamDataset(tmp_path / "ds").stats["action"]
    assert st["std"].tolist() == [0.0, 0.0] and st["q01"].tolist() == [1.0, 1.0]


def test_stats_differ_between_episodes_but_aggregate(tmp_path):
    write_dataset(tmp_path / "ds", lengths=(2, 9))
    import pandas as pd

    eps = pd.read_parquet(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet")
    counts = [int(c[0]) for c in eps["stats/action/count"]]
    assert counts == [2, 9]
