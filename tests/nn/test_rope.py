"""Tests for wamlab.nn.rope: RoFormer rotation, per-axis subspaces, LaST 4D-RoPE."""

import pytest
import torch

from wamlab.nn.rope import (
    LAST_4D_BASES,
    MultiAxisRoPE,
    apply_rope,
    last_4d_rope,
    last_4d_split,
)


def rotation_matrix(pos: float, dim: int, base: float) -> torch.Tensor:
    """Explicit block-diagonal RoFormer rotation R(pos) of size [dim, dim] (float64)."""
    r = torch.zeros(dim, dim, dtype=torch.float64)
    for i in range(dim // 2):
        theta = torch.tensor(pos * base ** (-2.0 * i / dim), dtype=torch.float64)
        c, s = torch.cos(theta), torch.sin(theta)
        r[2 * i, 2 * i], r[2 * i, 2 * i + 1] = c, -s
        r[2 * i + 1, 2 * i], r[2 * i + 1, 2 * i + 1] = s, c
    return r


def test_single_axis_matches_explicit_rotation_matrices():
    torch.manual_seed(0)
    dim, base = 8, 100.0
    rope = MultiAxisRoPE(dim, [dim], [base])
    pos = torch.tensor([0.0, 1.0, 3.0, 10.0, 37.0])
    x = torch.randn(2, 3, len(pos), dim)
    cos, sin = rope(pos[:, None])
    assert cos.shape == (len(pos), dim // 2)
    out = apply_rope(x, cos, sin)
    for n, p in enumerate(pos.tolist()):
        expected = x[:, :, n].double() @ rotation_matrix(p, dim, base).T
        torch.testing.assert_close(out[:, :, n].double(), expected, atol=1e-5, rtol=0)
    # [N] positions are accepted for a single axis
    torch.testing.assert_close(rope(pos)[0], cos)


def test_relative_property_per_axis():
    torch.manual_seed(0)
    rope = MultiAxisRoPE(12, [4, 4, 4], [1e4, 1e2, 10.0])
    q, k = torch.randn(1, 1, 1, 12), torch.randn(1, 1, 1, 12)

    def score(pq, pk):
        cq, sq = rope(torch.tensor([pq], dtype=torch.float32))
        ck, sk = rope(torch.tensor([pk], dtype=torch.float32))
        return (apply_rope(q, cq, sq) * apply_rope(k, ck, sk)).sum().item()

    for axis in range(3):
        shift = [0.0, 0.0, 0.0]
        shift[axis] = 5.0
        a = [1.0, 2.0, 3.0]
        b = [4.0, -1.0, 0.5]
        base = score(a, b)
        moved = score([x + s for x, s in zip(a, shift)], [x + s for x, s in zip(b, shift)])
        assert moved == pytest.approx(base, abs=1e-4)
    # changing the difference along an axis does change the score
    assert score([1.0, 2.0, 3.0], [4.0, -1.0, 0.5]) != pytest.approx(
        score([1.0, 2.0, 3.0], [4.0, 1.0, 0.5]), abs=1e-3
    )


def test_multi_axis_equals_per_axis_concatenation():
    torch.manual_seed(0)
    dims, bases = [4, 6, 2], [1e6, 1e4, 1e2]
    rope = MultiAxisRoPE(sum(dims), dims, bases)
    positions = torch.randint(0, 20, (2, 5, 3))  # [B, N, A] integer coordinates
    x = torch.randn(2, 4, 5, sum(dims))
    out = apply_rope(x, *rope(positions))  # [B, N, Dh/2] cos/sin: head axis inserted
    start = 0
    for a, (d, b) in enumerate(zip(dims, bases)):
        single = MultiAxisRoPE(d, [d], [b])
        part = apply_rope(x[..., start : start + d], *single(positions[..., a : a + 1]))
        torch.testing.assert_close(out[..., start : start + d], part)
        start += d


def test_rope_preserves_norm_and_identity_at_zero():
    torch.manual_seed(0)
    rope = last_4d_rope(16)
    x = torch.randn(1, 2, 6, 16)
    pos = torch.randint(0, 50, (6, 4))
    out = apply_rope(x, *rope(pos))
    torch.testing.assert_close(out.norm(dim=-1), x.norm(dim=-1))
    torch.testing.assert_close(apply_rope(x, *rope(torch.zeros(6, 4))), x)


def test_last_4d_split_and_bases():
    assert LAST_4D_BASES == (1e6, 1e4, 1e4, 1e2)
    assert last_4d_split(128) == (32, 32, 32, 32)
    assert last_4d_split(36) == (12, 8, 8, 8)
    rope = last_4d_rope(64)
    assert rope.axis_dims == (16, 16, 16, 16) and rope.bases == LAST_4D_BASES
    with pytest.raises(ValueError, match="head_dim"):
        last_4d_split(6)


def test_rope_validation():
    with pytest.raises(ValueError, match="sum to head_dim"):
        MultiAxisRoPE(8, [4, 2], [1e4, 1e4])
    with pytest.raises(ValueError, match="axis_dims\\[0\\]"):
        MultiAxisRoPE(8, [5, 3], [1e4, 1e4])
    with pytest.raises(ValueError, match="bases"):
        MultiAxisRoPE(8, [4, 4], [1e4])
    with pytest.raises(ValueError, match="head_dim"):
        MultiAxisRoPE(7, [7], [1e4])
    rope = MultiAxisRoPE(8, [4, 4], [1e4, 1e2])
    with pytest.raises(ValueError, match="positions"):
        rope(torch.zeros(5, 3))
    with pytest.raises(ValueError, match="positions"):
        apply_rope(torch.zeros(1, 1, 4, 8), *rope(torch.zeros(5, 2)))
