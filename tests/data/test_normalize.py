"""Normalizer: modes, exact inverse, zero range, clip, state_dict round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.data import FeatureSpec, Normalizer, WamDataset, feature_stats


@pytest.fixture
def stats():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (500, 3))
    x[:, 2] = 7.0  # constant dimension
    return {keys.ACTION: feature_stats(x, FeatureSpec.vector(3, "float64")),
            keys.OBS_MOTION: feature_stats(rng.normal(0, 5, (100, 2)), FeatureSpec.vector(2, "float64"))}


def test_modes_map_as_documented(stats):
    st = stats[keys.ACTION]
    lo, hi = st["q01"], st["q99"]
    n = Normalizer(stats, {keys.ACTION: "quantile"})
    x = torch.tensor(np.stack([lo, hi, (lo + hi) / 2]), dtype=torch.float64)
    y = n.normalize({keys.ACTION: x})[keys.ACTION]
    np.testing.assert_allclose(y[:, :2].numpy(), [[-1, -1], [1, 1], [0, 0]], atol=1e-12)
    assert torch.all(y[:, 2] == 0)  # zero range: x - center, no division by zero
    mm = Normalizer(stats, {keys.ACTION: "minmax"}).normalize(
        {keys.ACTION: torch.tensor(np.stack([st["min"], st["max"]]))})[keys.ACTION]
    np.testing.assert_allclose(mm[:, :2].numpy(), [[-1, -1], [1, 1]], atol=1e-12)
    z = Normalizer(stats, {keys.ACTION: "zscore"}).normalize(
        {keys.ACTION: torch.tensor(st["mean"] + st["std"])[None]})[keys.ACTION]
    np.testing.assert_allclose(z[0, :2].numpy(), [1, 1], atol=1e-12)
    assert torch.isfinite(z).all()


@pytest.mark.parametrize("mode", ["quantile", "zscore", "minmax", "identity"])
def test_round_trip_is_exact(stats, mode):
    n = Normalizer(stats, {keys.ACTION: mode, keys.OBS_MOTION: "zscore"})
    g = torch.Generator().manual_seed(0)
    batch = {keys.ACTION: torch.randn(4, 16, 3, generator=g) * 10,
             keys.OBS_MOTION: torch.randn(4, 2, 2, generator=g),
             keys.TASK: ["a"] * 4, "action_is_pad": torch.zeros(4, 16, dtype=torch.bool)}
    y = n.normalize(batch)
    assert y[keys.TASK] is batch[keys.TASK] and y["action_is_pad"] is batch["action_is_pad"]
    back = n.unnormalize(y)
    for k in (keys.ACTION, keys.OBS_MOTION):
        torch.testing.assert_close(back[k], batch[k], rtol=1e-6, atol=1e-5)
        assert back[k].dtype == batch[k].dtype
    b64 = {keys.ACTION: batch[keys.ACTION].double()}
    torch.testing.assert_close(n.unnormalize(n.normalize(b64))[keys.ACTION], b64[keys.ACTION],
                               rtol=1e-13, atol=1e-12)


def test_outside_values_not_clipped_unless_asked(stats):
    hi = stats[keys.ACTION]["q99"]
    x = torch.tensor(hi * 2 + 1)[None]
    assert Normalizer(stats, {keys.ACTION: "quantile"}).normalize({keys.ACTION: x})[keys.ACTION][0, 0] > 1
    c = Normalizer(stats, {keys.ACTION: "quantile"}, clip=True).normalize({keys.ACTION: x})[keys.ACTION]
    assert c.max() <= 1.0


def test_state_dict_json_round_trip_and_future_keys(stats):
    n = Normalizer(stats, {keys.ACTION: "quantile", "future.motion": "zscore"}, quantiles=("q10", "q90"))
    state = json.loads(json.dumps(n.state_dict()))
    m = Normalizer.from_state_dict(state)
    x = {keys.ACTION: torch.randn(2, 3), "future.motion": torch.randn(2, 5, 2)}
    a, b = n.normalize(x), m.normalize(x)
    for k in x:
        torch.testing.assert_close(a[k], b[k])
    # future.motion used observation.motion's stats
    want = (x["future.motion"] - torch.tensor(stats[keys.OBS_MOTION]["mean"])) / torch.tensor(
        stats[keys.OBS_MOTION]["std"])
    torch.testing.assert_close(a["future.motion"], want.float())
    with pytest.raises(KeyError, match="no stats"):
        Normalizer(stats, {"observation.nope": "zscore"})
    with pytest.raises(ValueError, match="mode"):
        Normalizer(stats, {keys.ACTION: "tanh"})


def test_with_dataset_stats_on_images(base_dataset):
    ds = WamDataset(base_dataset[0])
    n = Normalizer(ds.stats, {"observation.images.head": "zscore", keys.ACTION: "quantile"})
    img = torch.rand(2, 3, 3, 8, 10)  # [B, K, C, H, W]; stats [3, 1, 1] broadcast
    back = n.unnormalize(n.normalize({"observation.images.head": img}))
    torch.testing.assert_close(back["observation.images.head"], img, rtol=1e-5, atol=1e-6)
