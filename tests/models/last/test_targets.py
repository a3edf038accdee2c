"""Tests for LaST's offline latent targets (wamlab.models.last.targets)."""

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.data import WamDataset
from wamlab.data.samples import sample_path
from wamlab.data.windows import WindowDataset, collate
from wamlab.models.last.model import FUTURE_LATENT
from wamlab.models.last.targets import LatentTable, LatentWindows, _pool_grid, encode_frames

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def ds():
    return WamDataset(sample_path("PushToMark-robot"))


def _fake_latents(ds, arms=2, r=3, d=4, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(ds.num_frames, arms, r, d)) * 3.0 + 1.5).astype(np.float32)


def test_table_z_scores_with_training_episode_stats_only(ds):
    raw = _fake_latents(ds)
    train = [0]
    table = LatentTable(raw, ds, train)
    rows = np.arange(ds.episode_range(0).start, ds.episode_range(0).stop)
    z = table.z[rows]
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-4)
    np.testing.assert_allclose(table.z * table.std + table.mean, raw, rtol=1e-5, atol=1e-5)  # exact inverse
    with pytest.raises(ValueError, match="frames"):
        LatentTable(raw[1:], ds, train)


def test_latent_windows_gather_future_frames_arm_major_with_padding(ds):
    raw = _fake_latents(ds)
    table = LatentTable(raw, ds, list(range(ds.num_episodes)))
    win = WindowDataset(ds, horizon=8, keys=[keys.OBS_STATE])
    offsets = (2, 4, 6, 8)
    lw = LatentWindows(win, table, offsets)
    T = ds.episode_length(0)
    for t in (0, T - 5, T - 1):
        s = lw[t]
        z = s[FUTURE_LATENT].numpy().reshape(2, 4, 3, 4)  # arms, F, R, D
        pad = s[keys.pad_key(FUTURE_LATENT)].numpy()
        for f, o in enumerate(offsets):
            frame = min(t + o, T - 1)
            np.testing.assert_array_equal(z[:, f], table.z[frame])
            assert pad[f] == (t + o >= T)
    batch = collate([lw[0], lw[1]])
    assert batch[FUTURE_LATENT].shape == (2, 2 * 4 * 3, 4) and batch[keys.pad_key(FUTURE_LATENT)].shape == (2, 4)


def test_pool_grid_is_the_2x2_average():
    x = torch.randn(2, 64, 5)
    out = _pool_grid(x, 16)
    grid = x.view(2, 8, 8, 5)
    ref = grid.view(2, 4, 2, 4, 2, 5).mean(dim=(2, 4)).reshape(2, 16, 5)
    torch.testing.assert_close(out, ref)
    with pytest.raises(ValueError, match="square"):
        _pool_grid(torch.randn(1, 10, 3), 16)


@pytest.mark.parametrize("kind", ["geometry_registers", "geometry_pooled", "reconstruction", "semantic"])
def test_every_target_kind_gives_16_tokens_per_frame(kind):
    from wamlab.encoders.registry import get_encoder
    from wamlab.models.last.targets import ENCODER_OF

    try:
        enc = get_encoder(ENCODER_OF[kind], "cpu", train_if_missing=False, progress=False)
    except FileNotFoundError:
        pytest.skip("frozen cpu encoders are not cached on this machine")
    imgs = torch.randint(0, 255, (3, 3, 64, 64), dtype=torch.uint8)
    z = encode_frames(kind, enc, imgs)
    expect = enc.num_registers if kind == "geometry_registers" else 16  # pooled kinds: 16 per frame
    assert z.shape[:2] == (3, expect) and torch.isfinite(z).all()
    torch.testing.assert_close(encode_frames(kind, enc, imgs[1:2]), z[1:2], rtol=1e-4, atol=1e-4)  # per frame
    if kind == "geometry_registers":
        torch.testing.assert_close(z, enc(imgs).float())
    with pytest.raises(ValueError, match="kind"):
        encode_frames("video", enc, imgs)
