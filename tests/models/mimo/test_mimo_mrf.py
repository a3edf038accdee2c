"""MRF-Net dual-path attention (wamlab.models.mimo.mrf): windows, pooling, alpha limits."""

import math

import pytest
import torch
import torch.nn.functional as F

from wamlab.models.mimo.config import MIMOConfig
from wamlab.models.mimo.mrf import MRFAttention, TokenMap, pool_matrix, window_ids
from wamlab.nn.attention import Attention, attention, capture_attention

pytestmark = pytest.mark.usefixtures("one_thread")


D, HEADS = 20, 5


def _layer(n_grf, layout, seed=0):
    torch.manual_seed(seed)
    return MRFAttention(D, HEADS, n_grf, layout)


def _x(layout, b=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return layout.to_map(torch.randn(b, layout.n_tokens, D, generator=g))


def test_window_ids_and_pooling_match_avg_pool2d():
    ids = window_ids(5, 4, 2)  # 3 x 2 windows, the last row partial
    assert ids.view(5, 4).tolist() == [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3], [2, 2, 3, 3], [4, 4, 5, 5]]
    x = torch.randn(5 * 4, 3)
    p, nonempty = pool_matrix(ids, torch.ones(20, dtype=torch.bool))
    ref = F.avg_pool2d(x.T.reshape(1, 3, 5, 4), 2, ceil_mode=True).reshape(3, -1).T  # partial windows: mean of cells
    assert nonempty.all() and torch.allclose(p @ x, ref, atol=1e-6)
    valid = torch.arange(20) < 18  # last two cells are pad: never pooled
    p2, ne2 = pool_matrix(ids, valid)
    assert torch.allclose((p2 @ x)[4], (x[16] + x[17]) / 2, atol=1e-6)  # window 4: cells 16, 17
    assert not ne2[5] and (p2 @ x)[5].abs().max() == 0  # window 5 (cells 18, 19) is all pad


def test_token_map_layout():
    lay = TokenMap(n_grid_tokens=2 * 16, n_extra=4, width=4, window=3, grf_pool=2)
    assert (lay.height, lay.size) == (9, 36) and lay.valid.sum() == 36
    lay = TokenMap(n_grid_tokens=16, n_extra=3, width=4, window=2)
    assert (lay.height, lay.size, int(lay.valid.sum())) == (5, 20, 19)
    x = torch.randn(2, 19, 7)
    assert torch.equal(lay.from_map(lay.to_map(x)), x) and lay.to_map(x)[:, 19].abs().sum() == 0


@pytest.mark.parametrize("k", [2, 3])
def test_lrf_probabilities_never_cross_windows(k):
    lay = TokenMap(16, 3, width=4, window=k)
    layer = _layer(0, lay)
    _, probs = layer(_x(lay), return_probs=True)
    assert probs["grf"] is None
    p = probs["lrf"]  # [B, 5, size, size + n_windows]
    ids = lay.lrf_ids
    n_win = lay.lrf_pool.shape[0]
    key_win = torch.cat([ids, torch.arange(n_win)])
    valid_q = lay.valid
    cross = (ids[:, None] != key_win[None, :])  # [size, size + W]
    assert p[..., valid_q, :][..., cross[valid_q]].abs().max() == 0
    pad_keys = torch.cat([~lay.valid, torch.zeros(n_win, dtype=torch.bool)])
    assert p[..., pad_keys].abs().max() == 0  # pad cells are never attended to
    assert torch.allclose(p[..., valid_q, :].sum(-1), torch.ones(()), atol=1e-5)


def test_lrf_output_of_a_window_ignores_other_windows():
    lay = TokenMap(16, 3, width=4, window=2)
    layer = _layer(0, lay)
    x = _x(lay)
    y = layer(x)
    x2 = x.clone()
    x2[:, lay.lrf_ids == 0] += 5.0  # change window 0 only
    y2 = layer(x2)
    other = (lay.lrf_ids != 0) & lay.valid
    assert torch.allclose(y[:, other], y2[:, other], atol=1e-6)
    assert not torch.allclose(y[:, lay.lrf_ids == 0], y2[:, lay.lrf_ids == 0])


def test_alpha_zero_is_window_attention_slow_reference():
    lay = TokenMap(16, 3, width=4, window=2)
    layer = _layer(0, lay)
    x = _x(lay)
    y = layer(x)
    hd = D // HEADS
    ref = torch.zeros_like(y)
    heads = lambda t: t.unflatten(-1, (HEADS, hd)).transpose(1, 2)  # noqa: E731
    for w in range(lay.lrf_pool.shape[0]):
        members = ((lay.lrf_ids == w) & lay.valid).nonzero().flatten()
        if members.numel() == 0:
            continue
        tok = x[:, members]
        kv = torch.cat([tok, tok.mean(1, keepdim=True)], dim=1)  # the window's tokens + its average
        o = attention(heads(layer.q(tok)), heads(layer.k(kv)), heads(layer.v(kv)))
        ref[:, members] = layer.proj(o.transpose(1, 2).flatten(2))
    valid = lay.valid
    assert torch.allclose(y[:, valid], ref[:, valid], atol=1e-5)


def test_alpha_one_is_global_attention():
    lay = TokenMap(16, 3, width=4, window=2, grf_pool=1)
    layer = _layer(HEADS, lay)
    assert layer.gate is None
    x = _x(lay)
    y, probs = layer(x, return_probs=True)
    assert probs["lrf"] is None and probs["grf"].shape[-1] == lay.n_tokens  # keys: every real token
    ref = Attention(D, HEADS)
    with torch.no_grad():
        for name in ("q", "k", "v", "proj"):
            getattr(ref, name).weight.copy_(getattr(layer, name).weight)
        ref.proj.bias.copy_(layer.proj.bias)
    tokens = lay.from_map(x)
    assert torch.allclose(lay.from_map(y), ref(tokens), atol=1e-5)


def test_grf_pooling_reduces_keys_to_avg_pooled_cells():
    lay = TokenMap(16, 4, width=4, window=2, grf_pool=2)  # 5 x 4 map, no pad cell
    layer = _layer(HEADS, lay)
    x = _x(lay)
    _, probs = layer(x, return_probs=True)
    assert probs["grf"].shape[-1] == math.ceil(5 / 2) * 2
    pooled = F.avg_pool2d(x.transpose(1, 2).reshape(2, D, 5, 4), 2, ceil_mode=True).flatten(2).transpose(1, 2)
    hd = D // HEADS
    heads = lambda t: t.unflatten(-1, (HEADS, hd)).transpose(1, 2)  # noqa: E731
    ref = layer.proj(attention(heads(layer.q(x)), heads(layer.k(pooled)), heads(layer.v(pooled)))
                     .transpose(1, 2).flatten(2))
    assert torch.allclose(layer(x), ref, atol=1e-5)


def test_mixed_heads_split_and_capture():
    lay = TokenMap(16, 3, width=4, window=2)
    layer = _layer(2, lay)
    x = _x(lay)
    _, probs = layer(x, return_probs=True)
    assert probs["grf"].shape[1] == 2 and probs["lrf"].shape[1] == 3
    with capture_attention(layer) as rec:
        y = layer(x)
    assert len(rec) == 2 and rec[0].probs.shape[1] == 2 and rec[1].probs.shape[1] == 3
    assert torch.allclose(y, layer(x), atol=1e-6)  # capturing changes nothing
    # the gate starts at equal weights 1 + 1: the layer then equals the plain concatenation
    assert torch.count_nonzero(layer.gate.weight) == 0


def test_alpha_grid_gives_distinct_head_splits():
    splits = [MIMOConfig.from_preset("cpu", alpha=a).n_grf_heads for a in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)]
    assert splits == [0, 1, 2, 3, 4, 5]
    assert MIMOConfig.from_preset("paper").n_grf_heads == 4  # 0.4 * 10
    with pytest.raises(ValueError, match="alpha"):
        MIMOConfig.from_preset("cpu", alpha=1.5)
    with pytest.raises(ValueError, match="window"):
        MIMOConfig.from_preset("cpu", window=0)
