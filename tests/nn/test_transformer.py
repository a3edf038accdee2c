"""Tests for wamlab.nn.transformer: FeedForward and the (adaLN-Zero) TransformerBlock."""

import math

import pytest
import torch
import torch.nn.functional as F

from wamlab.nn.attention import branch_decoupled_mask
from wamlab.nn.rope import MultiAxisRoPE, apply_rope
from wamlab.nn.transformer import FeedForward, TransformerBlock


def ref_attention(attn, x, source, mask=None, rope=None):
    """Explicit multi-head attention with the module's weights: softmax(QK^T/sqrt(d)) V."""
    b, n, _ = x.shape
    h, d = attn.num_heads, attn.head_dim

    def heads(t):
        return t.reshape(b, t.shape[1], h, d).permute(0, 2, 1, 3)

    q = attn.q_norm(heads(x @ attn.q.weight.T))
    k = attn.k_norm(heads(source @ attn.k.weight.T))
    v = heads(source @ attn.v.weight.T)
    if rope is not None:
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
    scores = q @ k.transpose(-1, -2) / math.sqrt(d)
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    out = torch.softmax(scores, dim=-1) @ v
    return out.permute(0, 2, 1, 3).reshape(b, n, h * d) @ attn.proj.weight.T + attn.proj.bias


def ref_block(block, x, cond=None, mask=None, rope=None, context=None, context_valid=None):
    """TransformerBlock written out: pre-norm (adaLN-Zero if cond), attn, cross-attn, FFN."""
    dim = x.shape[-1]

    def ln(norm, t):
        w = None if norm.weight is None else norm.weight
        bias = None if norm.bias is None else norm.bias
        return F.layer_norm(t, (dim,), w, bias, eps=1e-6)

    if cond is not None:
        params = F.silu(cond) @ block.adaLN.linear.weight.T + block.adaLN.linear.bias
        chunks = [c[:, None, :] for c in params.chunk(9 if context is not None else 6, dim=-1)]
    else:
        chunks = None

    def sub(i, norm, t):
        if chunks is None:
            return ln(norm, t), 1.0
        shift, scale, gate = chunks[3 * i : 3 * i + 3]
        return ln(norm, t) * (1 + scale) + shift, gate

    m4 = None if mask is None else mask[:, None] if mask.ndim == 3 else mask
    h, g = sub(0, block.norm1, x)
    x = x + g * ref_attention(block.attn, h, h, m4, rope)
    i = 1
    if context is not None:
        cm = None if context_valid is None else context_valid[:, None, None, :]
        h, g = sub(1, block.norm_cross, x)
        x = x + g * ref_attention(block.cross_attn, h, context, cm)
        i = 2
    h, g = sub(i, block.norm2, x)
    ffn = block.ffn
    y = F.gelu(h @ ffn.fc1.weight.T + ffn.fc1.bias) @ ffn.fc2.weight.T + ffn.fc2.bias
    return x + g * y


def randomize_(module):
    torch.manual_seed(1)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, 0.3)


def test_feed_forward():
    torch.manual_seed(0)
    ffn = FeedForward(6, ratio=2.5, activation="silu")
    assert ffn.hidden_dim == 15
    x = torch.randn(2, 3, 6)
    expected = F.silu(x @ ffn.fc1.weight.T + ffn.fc1.bias) @ ffn.fc2.weight.T + ffn.fc2.bias
    torch.testing.assert_close(ffn(x), expected)
    with pytest.raises(ValueError, match="activation"):
        FeedForward(6, activation="swish2")


def test_plain_block_matches_reference_with_mask_rope_cross():
    torch.manual_seed(0)
    block = TransformerBlock(8, 2, ffn_ratio=2.0, context_dim=6, qkv_bias=False)
    randomize_(block)
    x, ctx = torch.randn(2, 5, 8), torch.randn(2, 3, 6)
    mask = torch.rand(2, 5, 5) > 0.3
    mask[..., 0] = True
    valid = torch.tensor([[True, True, True], [True, False, False]])
    rope = MultiAxisRoPE(4, [2, 2], [100.0, 10.0])(torch.randint(0, 9, (5, 2)))
    out = block(x, mask=mask, rope=rope, context=ctx, context_mask=valid)
    ref = ref_block(block, x, mask=mask, rope=rope, context=ctx, context_valid=valid)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


def test_adaln_zero_block_is_identity_at_init_and_matches_reference():
    torch.manual_seed(0)
    block = TransformerBlock(8, 2, cond_dim=4, context_dim=6, qk_norm=True)
    x, c, ctx = torch.randn(2, 5, 8), torch.randn(2, 4), torch.randn(2, 3, 6)
    torch.testing.assert_close(block(x, cond=c, context=ctx), x)  # all gates are zero
    assert block.norm1.weight is None  # LayerNorm without affine under adaLN
    randomize_(block)
    out = block(x, cond=c, context=ctx)
    torch.testing.assert_close(out, ref_block(block, x, cond=c, context=ctx), atol=1e-5, rtol=1e-5)

    no_cross = TransformerBlock(8, 2, cond_dim=4)
    randomize_(no_cross)
    out = no_cross(x, cond=c)
    torch.testing.assert_close(out, ref_block(no_cross, x, cond=c), atol=1e-5, rtol=1e-5)


def test_return_probs_and_validation():
    torch.manual_seed(0)
    block = TransformerBlock(8, 2, context_dim=6)
    x, ctx = torch.randn(2, 5, 8), torch.randn(2, 3, 6)
    out, probs = block(x, context=ctx, return_probs=True)
    torch.testing.assert_close(out, block(x, context=ctx))
    assert probs["self"].shape == (2, 2, 5, 5) and probs["cross"].shape == (2, 2, 5, 3)
    torch.testing.assert_close(probs["self"].sum(-1), torch.ones(2, 2, 5))
    with pytest.raises(ValueError, match="context"):
        block(x)
    with pytest.raises(ValueError, match="cond"):
        block(x, cond=torch.randn(2, 4), context=ctx)


def test_branch_decoupled_mask_lets_latent_tokens_be_dropped():
    """LaST inference skips the latent branch: context/action outputs must not change."""
    torch.manual_seed(0)
    blocks = [TransformerBlock(8, 2, cond_dim=4) for _ in range(2)]
    for b in blocks:
        randomize_(b)
    groups = torch.tensor([0, 0, 0, 1, 1, 1, 1, 2, 2])
    x, c = torch.randn(2, 9, 8), torch.randn(2, 4)
    keep = groups != 1

    def run(x, groups):
        mask = branch_decoupled_mask(groups)
        for b in blocks:
            x = b(x, cond=c, mask=mask)
        return x

    full = run(x, groups)
    without_latent = run(x[:, keep], groups[keep])
    torch.testing.assert_close(full[:, keep], without_latent, atol=1e-5, rtol=1e-5)
