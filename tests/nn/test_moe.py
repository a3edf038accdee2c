"""Tests for wamlab.nn.moe: LaST 1.0 task-routed MoE."""

import pytest
import torch

from wamlab.nn.moe import LAST_EXPERTS, TaskRoutedMoE
from wamlab.nn.transformer import FeedForward


def test_moe_matches_python_loop():
    torch.manual_seed(0)
    moe = TaskRoutedMoE(6, LAST_EXPERTS, ffn_ratio=2.0)
    x = torch.randn(2, 7, 6)
    groups = torch.tensor([0, 0, 1, 2, 1, 2, 0])
    out = moe(x, groups)
    for b in range(2):
        for n in range(7):
            expert = moe.experts[LAST_EXPERTS[groups[n]]]
            torch.testing.assert_close(out[b, n], expert(x[b, n]), atol=1e-6, rtol=1e-6)
    per_sample = torch.stack([groups, groups.flip(0)])
    out = moe(x, per_sample)
    for b in range(2):
        for n in range(7):
            expert = moe.experts[LAST_EXPERTS[per_sample[b, n]]]
            torch.testing.assert_close(out[b, n], expert(x[b, n]), atol=1e-6, rtol=1e-6)


def test_tied_experts_equal_single_ffn():
    torch.manual_seed(0)
    ffn = FeedForward(6, 3.0)
    moe = TaskRoutedMoE.from_dense(ffn)
    x = torch.randn(3, 5, 6)
    groups = torch.randint(0, 3, (3, 5))
    torch.testing.assert_close(moe(x, groups), ffn(x), atol=1e-6, rtol=1e-6)


def test_unrouted_expert_gets_no_gradient():
    torch.manual_seed(0)
    moe = TaskRoutedMoE(6, ("context", "latent", "action"))
    x = torch.randn(2, 4, 6, requires_grad=True)
    out = moe(x, torch.tensor([0, 2, 2, 0]))  # nothing routed to "latent"
    out.square().sum().backward()
    for p in moe.experts["latent"].parameters():
        assert p.grad is None or torch.all(p.grad == 0)
    for name in ("context", "action"):
        assert moe.experts[name].fc1.weight.grad.abs().sum() > 0
    assert moe.expert_index("action") == 2


def test_moe_validation():
    moe = TaskRoutedMoE(6, ("a", "b"))
    x = torch.randn(1, 3, 6)
    with pytest.raises(ValueError, match="groups values"):
        moe(x, torch.tensor([0, 1, 2]))
    with pytest.raises(ValueError, match="groups must be"):
        moe(x, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="integer"):
        moe(x, torch.tensor([0.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="unique"):
        TaskRoutedMoE(6, ("a", "a"))
    with pytest.raises(ValueError, match="unknown expert"):
        moe.expert_index("c")
