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
    varying = slice(None) if mode == "identity" else slice(0, 2)  # dim 2 is constant: held (below)
    for k in (keys.ACTION, keys.OBS_MOTION):
        torch.testing.assert_close(back[k][..., varying], batch[k][..., varying], rtol=1e-6, atol=1e-5)
        assert back[k].dtype == batch[k].dtype
    b64 = {keys.ACTION: batch[keys.ACTION].double()}
    torch.testing.assert_close(n.unnormalize(n.normalize(b64))[keys.ACTION][..., varying],
                               b64[keys.ACTION][..., varying], rtol=1e-13, atol=1e-12)
    on_data = torch.full((2, 3), 7.0, dtype=torch.float64)  # the constant dim round-trips on the data
    on_data[:, :2] = torch.tensor(stats[keys.ACTION]["mean"][:2])
    torch.testing.assert_close(n.unnormalize(n.normalize({keys.ACTION: on_data}))[keys.ACTION], on_data)


def _slow_quantile(x, lo, hi, eps):
    """The documented map, one dimension at a time: constant below ``eps``, else [lo, hi] -> [-1, 1]."""
    out = []
    for d in range(len(lo)):
        half = (hi[d] - lo[d]) / 2
        center = (hi[d] + lo[d]) / 2
        out.append((x[..., d] - center) / (1.0 if abs(half) < eps else half))
    return np.stack(out, -1)


def test_an_output_the_data_never_move_is_held_at_its_constant(stats):
    n = Normalizer(stats, {keys.ACTION: "quantile"})
    model_out = torch.tensor([[0.3, -0.2, 0.25], [0.0, 0.0, -0.9]], dtype=torch.float64)
    act = n.unnormalize({keys.ACTION: model_out})[keys.ACTION]
    assert torch.all(act[:, 2] == 7.0)  # whatever the model says on the constant dim
    st = stats[keys.ACTION]
    half, center = (st["q99"] - st["q01"]) / 2, (st["q99"] + st["q01"]) / 2
    np.testing.assert_allclose(act[:, :2].numpy(), model_out[:, :2].numpy() * half[:2] + center[:2], rtol=1e-12)
    plain = Normalizer(stats, {keys.ACTION: "quantile"}, hold_constant=False)
    torch.testing.assert_close(plain.unnormalize({keys.ACTION: model_out})[keys.ACTION][:, 2], model_out[:, 2] + 7.0)
    old_state = {k: v for k, v in n.state_dict().items() if k != "hold_constant"}  # a checkpoint from before
    assert Normalizer.from_state_dict(old_state).hold_constant
    assert not Normalizer.from_state_dict(plain.state_dict()).hold_constant


def test_a_feature_that_barely_varies_is_not_amplified():
    # Being's left-hand closure on PushToMark: 0 in the demonstrations but for a 99th percentile of 1.6e-5
    x = np.zeros((400, 2))
    x[-5:, 0] = 1.64e-5
    x[:, 1] = np.linspace(-1, 1, 400)
    stats = {keys.OBS_STATE: feature_stats(x, FeatureSpec.vector(2, "float64"))}
    st = stats[keys.OBS_STATE]
    closed_loop = np.array([[0.03, 0.5]])  # the policy's own state: the hand closed a little
    y = Normalizer(stats, {keys.OBS_STATE: "quantile"}).normalize(
        {keys.OBS_STATE: torch.tensor(closed_loop)})[keys.OBS_STATE].numpy()
    np.testing.assert_allclose(y, _slow_quantile(closed_loop, st["q01"], st["q99"], 1e-4), rtol=1e-12)
    assert abs(y[0, 0]) < 0.05  # at eps = 1e-8 it read about 3,700
    old = Normalizer(stats, {keys.OBS_STATE: "quantile"}, eps=1e-8).normalize(
        {keys.OBS_STATE: torch.tensor(closed_loop)})[keys.OBS_STATE].numpy()
    assert old[0, 0] > 1000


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
