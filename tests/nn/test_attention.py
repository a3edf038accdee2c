"""Tests for wamlab.nn.attention: functional attention, the module, capture, mask builders."""

import math

import pytest
import torch
from torch import nn

from wamlab.nn.attention import (
    Attention,
    attention,
    branch_decoupled_mask,
    capture_attention,
    chunk_mask,
    chunk_mask_from_flags,
    group_mask,
    key_padding_mask,
)
from wamlab.nn.rope import MultiAxisRoPE, apply_rope


def loop_attention(q, k, v, mask=None):
    """Slow reference: per (batch, head, query) softmax(q k^T / sqrt(d)) with masked_fill.

    ``mask`` is a full [B, H, N, M] bool tensor; rows without an allowed key give zeros.
    """
    b_, h_, n_, _ = q.shape
    m_ = k.shape[2]
    out = torch.zeros_like(q)
    probs = torch.zeros(b_, h_, n_, m_)
    for b in range(b_):
        for h in range(h_):
            for i in range(n_):
                s = (k[b, h] @ q[b, h, i]) / math.sqrt(q.shape[-1])
                if mask is not None:
                    if not mask[b, h, i].any():
                        continue
                    s = s.masked_fill(~mask[b, h, i], float("-inf"))
                p = torch.softmax(s, dim=-1)
                probs[b, h, i] = p
                out[b, h, i] = p @ v[b, h]
    return out, probs


def test_attention_matches_loop_reference_both_paths():
    torch.manual_seed(0)
    q, k, v = torch.randn(2, 3, 5, 4), torch.randn(2, 3, 6, 4), torch.randn(2, 3, 6, 4)
    mask = torch.rand(2, 3, 5, 6) > 0.4
    mask[0, 1, 2] = False  # a fully masked row
    ref_out, ref_probs = loop_attention(q, k, v, mask)
    fast = attention(q, k, v, mask)
    slow, probs = attention(q, k, v, mask, return_probs=True)
    torch.testing.assert_close(slow, ref_out, atol=1e-5, rtol=0)
    torch.testing.assert_close(probs, ref_probs, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=0)
    assert torch.all(fast[0, 1, 2] == 0) and torch.all(probs[0, 1, 2] == 0)
    # no mask
    ref_out, _ = loop_attention(q, k, v)
    torch.testing.assert_close(attention(q, k, v), ref_out, atol=1e-5, rtol=0)


def test_fully_masked_rows_are_zero_with_finite_gradients():
    torch.manual_seed(0)
    q = torch.randn(1, 2, 4, 8, requires_grad=True)
    k = torch.randn(1, 2, 4, 8, requires_grad=True)
    v = torch.randn(1, 2, 4, 8, requires_grad=True)
    mask = torch.ones(4, 4, dtype=torch.bool)
    mask[3] = False  # query 3 may attend nothing
    for return_probs in (False, True):
        out = attention(q, k, v, mask, return_probs=return_probs)
        out = out[0] if return_probs else out
        assert not torch.isnan(out).any()
        assert torch.all(out[:, :, 3] == 0)
        out.sum().backward()
        for t in (q, k, v):
            assert torch.isfinite(t.grad).all()
            t.grad = None


def test_mask_shapes_2d_3d_4d():
    torch.manual_seed(0)
    q, k, v = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 5, 4), torch.randn(2, 3, 5, 4)
    m3 = torch.rand(2, 4, 5) > 0.3  # [B, N, M]: head axis inserted
    full = m3[:, None].expand(2, 3, 4, 5)
    torch.testing.assert_close(attention(q, k, v, m3), attention(q, k, v, full))
    m2 = torch.rand(4, 5) > 0.3
    torch.testing.assert_close(attention(q, k, v, m2), attention(q, k, v, m2.expand(2, 3, 4, 5)))
    with pytest.raises(ValueError, match="boolean"):
        attention(q, k, v, m2.float())


def test_attention_module_self_and_cross_match_reference():
    torch.manual_seed(0)
    attn = Attention(8, 2, qkv_bias=True)
    x = torch.randn(2, 5, 8)
    mask = torch.rand(2, 5, 5) > 0.3
    mask[..., 0] = True

    def heads(t):
        return t.view(t.shape[0], t.shape[1], 2, 4).transpose(1, 2)

    q, k, v = heads(attn.q(x)), heads(attn.k(x)), heads(attn.v(x))
    ref, ref_p = loop_attention(q, k, v, mask[:, None].expand(2, 2, 5, 5))
    ref = attn.proj(ref.transpose(1, 2).reshape(2, 5, 8))
    out, p = attn(x, mask=mask, return_probs=True)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(p, ref_p, atol=1e-5, rtol=0)
    torch.testing.assert_close(attn(x, mask=mask), ref, atol=1e-5, rtol=0)

    cross = Attention(8, 2, kv_dim=6)
    ctx = torch.randn(2, 3, 6)
    valid = torch.tensor([[True, True, False], [True, False, False]])
    out = cross(x, ctx, mask=key_padding_mask(valid))
    ctx2 = ctx.clone()
    ctx2[0, 2] = 100.0
    ctx2[1, 1:] = -7.0  # padded text tokens must not matter
    torch.testing.assert_close(cross(x, ctx2, mask=key_padding_mask(valid)), out)
    q, k, v = heads(cross.q(x)), heads(cross.k(ctx)), heads(cross.v(ctx))
    ref, _ = loop_attention(q, k, v, valid[:, None, None, :].expand(2, 2, 5, 3))
    torch.testing.assert_close(
        out, cross.proj(ref.transpose(1, 2).reshape(2, 5, 8)), atol=1e-5, rtol=0
    )


def test_attention_module_rope_and_qk_norm():
    torch.manual_seed(0)
    attn = Attention(8, 2, qk_norm=True)
    rope = MultiAxisRoPE(4, [4], [100.0])
    x = torch.randn(1, 6, 8)
    cos, sin = rope(torch.arange(6))

    def heads(t):
        return t.view(1, 6, 2, 4).transpose(1, 2)

    q = apply_rope(attn.q_norm(heads(attn.q(x))), cos, sin)
    k = apply_rope(attn.k_norm(heads(attn.k(x))), cos, sin)
    ref, _ = loop_attention(q, k, heads(attn.v(x)))
    ref = attn.proj(ref.transpose(1, 2).reshape(1, 6, 8))
    torch.testing.assert_close(attn(x, rope=(cos, sin)), ref, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="rope"):
        attn(x, context=x, rope=(cos, sin))
    with pytest.raises(ValueError, match="divisible"):
        Attention(10, 3)


class TwoLayers(nn.Module):
    def __init__(self):
        super().__init__()
        self.first = Attention(8, 2)
        self.second = nn.ModuleDict({"cross": Attention(8, 2, kv_dim=4)})

    def forward(self, x, ctx):
        x = x + self.first(x)
        x = x + self.second["cross"](x, ctx)
        return x + self.first(x)  # called twice: recorded twice


def test_capture_attention_records_in_call_order():
    torch.manual_seed(0)
    model = TwoLayers()
    x, ctx = torch.randn(2, 5, 8), torch.randn(2, 3, 4)
    plain = model(x, ctx)
    with capture_attention(model) as rec:
        captured = model(x, ctx)
    torch.testing.assert_close(captured, plain, atol=1e-5, rtol=0)
    assert rec.names == ["first", "second.cross", "first"]
    assert [tuple(p.shape) for p in rec.probs] == [(2, 2, 5, 5), (2, 2, 5, 3), (2, 2, 5, 5)]
    assert not rec.probs[0].requires_grad
    torch.testing.assert_close(rec.probs[1].sum(-1), torch.ones(2, 2, 5))
    _, p_first = model.first(x, return_probs=True)
    torch.testing.assert_close(rec.probs[0], p_first)
    assert list(rec.by_layer()) == ["first", "second.cross"]
    assert len(rec.by_layer()["first"]) == 2
    # outside the context nothing is recorded any more
    model(x, ctx)
    assert len(rec) == 3
    assert all(m._recorder is None for m in model.modules() if isinstance(m, Attention))
    with capture_attention(model, include=lambda n: "cross" in n) as rec2:
        model(x, ctx)
    assert rec2.names == ["second.cross"]


def test_group_mask_matches_loop():
    torch.manual_seed(0)
    groups = torch.tensor([0, 2, 1, 1, 0, 2])
    allow = torch.rand(3, 3) > 0.5
    m = group_mask(groups, allow)
    for i in range(6):
        for j in range(6):
            assert m[i, j].item() == allow[groups[i], groups[j]].item()
    batched = group_mask(torch.stack([groups, groups.flip(0)]), allow)
    assert batched.shape == (2, 6, 6)
    torch.testing.assert_close(batched[1], group_mask(groups.flip(0), allow))
    with pytest.raises(ValueError, match="groups values"):
        group_mask(torch.tensor([0, 3]), allow)
    with pytest.raises(ValueError, match="allow"):
        group_mask(groups, torch.ones(3, 2, dtype=torch.bool))


def test_chunk_mask_being():
    m = chunk_mask(2, 3)
    H, F = True, False  # noqa: N806
    expected = torch.tensor(
        [
            [H, H, F, F, F],
            [H, H, F, F, F],
            [H, H, H, H, H],
            [H, H, H, H, H],
            [H, H, H, H, H],
        ]
    )
    assert torch.equal(m, expected)
    # interleaved modalities: [video hist, video fut, motion hist, motion fut]
    flags = torch.tensor([False, True, False, True])
    m = chunk_mask_from_flags(flags)
    for i in range(4):
        for j in range(4):
            assert m[i, j].item() == (bool(flags[i]) or not bool(flags[j]))


def test_branch_decoupled_mask_last():
    groups = torch.tensor([0, 0, 1, 1, 2, 2])  # context, latent, action
    m = branch_decoupled_mask(groups)
    allowed = {(0, 0), (1, 0), (1, 1), (2, 0), (2, 2)}
    for i in range(6):
        for j in range(6):
            assert m[i, j].item() == ((groups[i].item(), groups[j].item()) in allowed)
    m2 = branch_decoupled_mask(groups, latent_attends_action=True)
    assert m2[2, 4] and not m2[4, 2]
    with pytest.raises(ValueError, match="ids"):
        branch_decoupled_mask(torch.tensor([0, 5]))
