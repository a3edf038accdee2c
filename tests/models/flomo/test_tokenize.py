"""FLOMO §3.3 tokenized scene flow: percentile RGB rendering, grids, patches, latents."""

import numpy as np
import pytest
import torch

from wamlab.encoders.reconstruction import PRESETS, ConvAutoencoder
from wamlab.models.flomo.tokenize import FlowTokenizer, flow_grid, patchify, unpatchify

pytestmark = pytest.mark.usefixtures("one_thread")


def _flows(seed=0, n=5000):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)) * np.array([0.02, 0.05, 0.01]) + np.array([0.0, 0.01, -0.003])


def test_percentile_rgb_round_trip_within_quantisation():
    f = _flows()
    tok = FlowTokenizer.from_flows(f)
    np.testing.assert_allclose(tok.lo, np.percentile(f, 1, axis=0))
    np.testing.assert_allclose(tok.hi, np.percentile(f, 99, axis=0))
    inside = f[((f >= tok.lo) & (f <= tok.hi)).all(1)]
    assert len(inside) > 0.9 * len(f)
    rgb = tok.to_rgb(inside)
    assert rgb.dtype == np.uint8
    back = tok.from_rgb(rgb)
    err = np.abs(back - inside).max(axis=0)
    assert np.all(err <= tok.quantisation_error() + 1e-12)
    # and the bound is tight: half a step is reached on many points
    assert np.all(err > 0.8 * tok.quantisation_error())
    # the range ends map to 0 and 255 exactly; values outside are clipped to them
    np.testing.assert_array_equal(tok.to_rgb(np.stack([tok.lo, tok.hi])), [[0] * 3, [255] * 3])
    np.testing.assert_array_equal(tok.to_rgb(tok.hi[None] + 1.0), [[255] * 3])
    np.testing.assert_allclose(tok.from_rgb(tok.to_rgb(tok.lo[None] - 1.0)), tok.lo[None])


def test_percentiles_respect_masks_and_bad_range_raises():
    f = _flows(1, 200)
    mask = np.zeros(200, bool)
    mask[:50] = True
    tok = FlowTokenizer.from_flows([f], masks=[mask])
    np.testing.assert_allclose(tok.lo, np.percentile(f[:50], 1, axis=0))
    with pytest.raises(ValueError, match="hi must exceed lo"):
        FlowTokenizer([0, 0, 0], [1, 0, 1])


def test_flow_grid_row_major_and_invalid_cells_zero():
    g = 3
    flow = np.arange(2 * g * g * 3, dtype=np.float32).reshape(2, g * g, 3)
    valid = np.ones((2, g * g), bool)
    valid[1, 4] = False
    flow[0, 7, 1] = np.nan
    out = flow_grid(flow, valid, g)
    assert out.shape == (2, g, g, 3)
    np.testing.assert_array_equal(out[1, 0, 2], flow[1, 2])  # cell 2 = row 0, column 2
    np.testing.assert_array_equal(out[1, 1, 1], 0.0)  # invalid
    np.testing.assert_array_equal(out[0, 2, 1], 0.0)  # NaN
    with pytest.raises(ValueError, match="flow must be"):
        flow_grid(flow[:, :5], None, g)


def test_patchify_exact_inverse_and_token_content():
    z = torch.randn(2, 3, 4, 8, 8)
    t = patchify(z, 2)
    assert t.shape == (2, 3 * 16, 16)
    torch.testing.assert_close(unpatchify(t, 3, 4, 8, 2), z, rtol=0, atol=0)
    # token of frame 1, patch row 2, patch column 3 holds z[:, 1, :, 4:6, 6:8] in (C, py, px) order
    torch.testing.assert_close(t[:, 16 + 2 * 4 + 3], z[:, 1, :, 4:6, 6:8].reshape(2, -1), rtol=0, atol=0)


def test_encode_decode_shapes_and_nearest_rgb_blocks():
    torch.manual_seed(0)
    enc = ConvAutoencoder(PRESETS["test"]).eval()  # untrained, 32 px -> [4, 8, 8]
    tok = FlowTokenizer([-0.1] * 3, [0.1] * 3, enc)
    grid = np.random.default_rng(0).uniform(-0.1, 0.1, size=(2, 5, 16, 16, 3))
    img = tok.rgb_images(grid)
    assert img.shape == (2, 5, 3, 32, 32)
    # one query cell = one 2x2 block of the encoder image, equal to its RGB value / 255
    expect = torch.from_numpy(tok.to_rgb(grid)).float().div(255).movedim(-1, -3)
    torch.testing.assert_close(img[..., ::2, ::2], expect)
    torch.testing.assert_close(img[..., 1::2, 1::2], expect)
    z = tok.encode_flow(grid)
    assert z.shape == (2, 5, 4, 8, 8)
    back = tok.decode_flow(z)
    assert back.shape == (2, 5, 32, 32, 3)
    assert np.all(back >= tok.lo - 1e-9) and np.all(back <= tok.hi + 1e-9)
    with pytest.raises(RuntimeError, match="no encoder"):
        FlowTokenizer([-1] * 3, [1] * 3).encode_flow(grid)
