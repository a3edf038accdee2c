"""Tests for wamlab.nn.embed: DiT timestep embedding, adaLN, sinusoidal positions."""

import math

import pytest
import torch

from wamlab.nn.embed import (
    AdaLNModulation,
    TimestepEmbedder,
    modulate,
    sinusoidal_positions_1d,
    sinusoidal_positions_2d,
    timestep_embedding,
)


def test_timestep_embedding_reference_values():
    # dim 6, max_period 1e4: half = 3, freqs = [1, 1e4^(-1/3), 1e4^(-2/3)]
    # = [1, 0.0464158883, 0.0021544347]; layout [cos(t f_i)..., sin(t f_i)...].
    emb = timestep_embedding(torch.tensor([0.0, 1.0, 500.0]), 6)
    expected = torch.tensor(
        [
            [1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            [0.5403023, 0.9989230, 0.9999977, 0.8414710, 0.0463992, 0.0021544],
            [-0.8838493, -0.3466532, 0.4737807, -0.4677718, -0.9379934, 0.8806428],
        ]
    )
    torch.testing.assert_close(emb, expected, atol=2e-5, rtol=0)


def test_timestep_embedding_matches_formula_loop():
    t = torch.tensor([0.3, 7.0, 99.0])
    dim, period = 10, 50.0
    emb = timestep_embedding(t, dim, max_period=period)
    for b in range(len(t)):
        for i in range(dim // 2):
            f = math.exp(-math.log(period) * i / (dim // 2))
            assert emb[b, i].item() == pytest.approx(math.cos(t[b].item() * f), abs=1e-5)
            assert emb[b, dim // 2 + i].item() == pytest.approx(math.sin(t[b].item() * f), abs=1e-5)


def test_timestep_embedding_odd_dim_and_scale():
    t = torch.tensor([0.25, 0.5])
    emb = timestep_embedding(t, 7)
    assert emb.shape == (2, 7)
    assert torch.all(emb[:, -1] == 0)
    torch.testing.assert_close(emb[:, :6], timestep_embedding(t, 6))
    torch.testing.assert_close(
        timestep_embedding(t, 8, scale=1000.0), timestep_embedding(t * 1000.0, 8)
    )


def test_timestep_embedding_validation():
    with pytest.raises(ValueError, match="dim"):
        timestep_embedding(torch.zeros(2), 0)
    with pytest.raises(ValueError, match="t must be"):
        timestep_embedding(torch.zeros(2, 1), 4)


def test_timestep_embedder_uses_scaled_sinusoid():
    torch.manual_seed(0)
    emb = TimestepEmbedder(16, freq_dim=8)  # default scale 1000 for tau in [0, 1]
    t = torch.tensor([0.0, 0.5, 1.0])
    freq = timestep_embedding(t * 1000.0, 8)
    lin1, lin2 = emb.mlp[0], emb.mlp[2]
    h = freq @ lin1.weight.T + lin1.bias
    expected = (h * torch.sigmoid(h)) @ lin2.weight.T + lin2.bias
    torch.testing.assert_close(emb(t), expected)
    assert emb(t).shape == (3, 16)


def test_adaln_zero_init_and_modulate():
    torch.manual_seed(0)
    ada = AdaLNModulation(cond_dim=5, dim=4, n_chunks=3)
    chunks = ada(torch.randn(2, 5))
    assert len(chunks) == 3
    for c in chunks:
        assert c.shape == (2, 4)
        assert torch.all(c == 0)
    torch.nn.init.normal_(ada.linear.weight)
    c = torch.randn(2, 5)
    out = torch.cat(ada(c), dim=-1)
    torch.testing.assert_close(
        out, torch.nn.functional.silu(c) @ ada.linear.weight.T + ada.linear.bias
    )

    x = torch.randn(2, 3, 4)
    shift, scale = torch.randn(2, 4), torch.randn(2, 4)
    y = modulate(x, shift, scale)
    for b in range(2):
        for n in range(3):
            torch.testing.assert_close(y[b, n], x[b, n] * (1 + scale[b]) + shift[b])


def test_sinusoidal_positions_1d_and_2d():
    p1 = sinusoidal_positions_1d(5, 8)
    torch.testing.assert_close(p1, timestep_embedding(torch.arange(5.0), 8))
    h, w, dim = 3, 4, 12
    p2 = sinusoidal_positions_2d(h, w, dim)
    assert p2.shape == (h * w, dim)
    ey, ex = sinusoidal_positions_1d(h, dim // 2), sinusoidal_positions_1d(w, dim // 2)
    for y in range(h):
        for x in range(w):
            torch.testing.assert_close(p2[y * w + x], torch.cat([ey[y], ex[x]]))
    with pytest.raises(ValueError, match="dim"):
        sinusoidal_positions_2d(2, 2, 7)
