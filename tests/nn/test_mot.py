"""Tests for wamlab.nn.mot: Mixture-of-Transformers block (Being-M0.7 §3.3)."""

import pytest
import torch

from wamlab.nn.attention import capture_attention, group_mask
from wamlab.nn.mot import MoTBlock
from wamlab.nn.rope import MultiAxisRoPE
from wamlab.nn.transformer import TransformerBlock

MODS = ("video", "motion")


def randomize_(module, seed=1):
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, 0.3)


def inputs(n_video=4, n_motion=3, batch=2):
    torch.manual_seed(0)
    return {"video": torch.randn(batch, n_video, 8), "motion": torch.randn(batch, n_motion, 8)}


@pytest.mark.parametrize("adaln", [False, True])
@pytest.mark.parametrize("use_mask", [False, True])
@pytest.mark.parametrize("cross", [False, True])
def test_tied_mot_equals_dense_block(adaln, use_mask, cross):
    dense = TransformerBlock(
        8, 2, ffn_ratio=3.0, cond_dim=4 if adaln else None, context_dim=5 if cross else None
    )
    randomize_(dense)
    mot = MoTBlock.from_dense(dense, MODS)
    xs = inputs()
    x = torch.cat([xs["video"], xs["motion"]], dim=1)
    kw = {}
    if adaln:
        kw["cond"] = torch.randn(2, 4)
    if use_mask:
        mask = torch.rand(2, 7, 7) > 0.4
        mask[..., 0] = True
        kw["mask"] = mask
    if cross:
        kw["context"] = torch.randn(2, 3, 5)
        kw["context_mask"] = torch.tensor([[True, True, False], [True, True, True]])
    kw["rope"] = MultiAxisRoPE(4, [4], [50.0])(torch.arange(7))
    ref = dense(x, **kw)
    out = mot(xs, **kw)
    torch.testing.assert_close(out["video"], ref[:, :4], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["motion"], ref[:, 4:], atol=1e-5, rtol=1e-5)


def test_tied_mot_per_query_context_mask_and_dict_cond():
    dense = TransformerBlock(8, 2, cond_dim=4, context_dim=5, qk_norm=True, qkv_bias=True)
    randomize_(dense)
    mot = MoTBlock.from_dense(dense, MODS)
    xs = inputs()
    x = torch.cat([xs["video"], xs["motion"]], dim=1)
    c, ctx = torch.randn(2, 4), torch.randn(2, 3, 5)
    cmask = torch.rand(2, 7, 3) > 0.3
    cmask[..., 0] = True
    ref = dense(x, cond=c, context=ctx, context_mask=cmask)
    out = mot(xs, cond={"video": c, "motion": c}, context=ctx, context_mask=cmask)
    torch.testing.assert_close(
        torch.cat([out["video"], out["motion"]], 1), ref, atol=1e-5, rtol=1e-5
    )


def test_missing_and_empty_modalities():
    dense = TransformerBlock(8, 2, cond_dim=4)
    randomize_(dense)
    mot = MoTBlock.from_dense(dense, MODS)
    randomize_(mot.ffn["video"], seed=3)  # untie one modality: motion-only must not care
    xs = inputs()
    c = torch.randn(2, 4)
    motion_only = mot({"motion": xs["motion"]}, cond=c)
    assert set(motion_only) == {"motion"}
    torch.testing.assert_close(
        motion_only["motion"], dense(xs["motion"], cond=c), atol=1e-5, rtol=1e-5
    )
    empty = mot({"video": xs["video"][:, :0], "motion": xs["motion"]}, cond=c)
    assert empty["video"].shape == (2, 0, 8)
    torch.testing.assert_close(empty["motion"], motion_only["motion"])


def test_per_modality_ffn_ratio_and_validation():
    mot = MoTBlock(8, 2, MODS, ffn_ratio={"video": 6.0, "motion": 2.0})
    assert mot.ffn["video"].hidden_dim == 48 and mot.ffn["motion"].hidden_dim == 16
    with pytest.raises(ValueError, match="ffn_ratio"):
        MoTBlock(8, 2, MODS, ffn_ratio={"video": 6.0})
    with pytest.raises(ValueError, match="unique"):
        MoTBlock(8, 2, ("video", "video"))
    xs = inputs()
    with pytest.raises(ValueError, match="unknown modality"):
        mot({"video": xs["video"], "audio": xs["motion"]})
    with pytest.raises(ValueError, match="mask"):
        mot({"video": xs["video"]}, mask=torch.ones(7, 7, dtype=torch.bool))
    with pytest.raises(ValueError, match="FFN width"):
        mot.load_dense_(TransformerBlock(8, 2, ffn_ratio=4.0))
    adaln = MoTBlock(8, 2, MODS, cond_dim=4)
    with pytest.raises(ValueError, match="cond"):
        adaln({"video": xs["video"], "motion": xs["motion"]}, cond={"video": torch.randn(2, 4)})


def test_parameters_are_truly_per_modality():
    mot = MoTBlock(8, 2, MODS, ffn_ratio={"video": 2.0, "motion": 3.0}, cond_dim=4, context_dim=5)
    randomize_(mot)
    xs = inputs()
    no_cross_modality = group_mask(torch.tensor([0] * 4 + [1] * 3), torch.eye(2, dtype=torch.bool))
    out = mot(xs, cond=torch.randn(2, 4), mask=no_cross_modality, context=torch.randn(2, 3, 5))
    out["motion"].square().sum().backward()
    for name, p in mot.named_parameters():
        if ".video" in name:
            assert p.grad is None or torch.all(p.grad == 0), name
    for name in (
        "ffn.motion.fc1.weight",
        "attn.q.motion.weight",
        "adaLN.motion.linear.weight",
        "cross_attn.motion.k.weight",
    ):
        assert mot.get_parameter(name).grad.abs().sum() > 0, name
    # with shared attention, motion does read video tokens (through video's k/v weights)
    mot.zero_grad()
    out = mot(xs, cond=torch.randn(2, 4), context=torch.randn(2, 3, 5))
    out["motion"].square().sum().backward()
    assert mot.attn.k["video"].weight.grad.abs().sum() > 0
    assert mot.ffn["video"].fc1.weight.grad is None or torch.all(
        mot.ffn["video"].fc1.weight.grad == 0
    )


def test_mot_return_probs_and_capture():
    dense = TransformerBlock(8, 2, context_dim=5)
    randomize_(dense)
    mot = MoTBlock.from_dense(dense, MODS)
    xs = inputs()
    ctx = torch.randn(2, 3, 5)
    x = torch.cat([xs["video"], xs["motion"]], dim=1)
    _, ref_probs = dense(x, context=ctx, return_probs=True)
    out, probs = mot(xs, context=ctx, return_probs=True)
    torch.testing.assert_close(probs["self"], ref_probs["self"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        probs["cross"]["motion"], ref_probs["cross"][:, :, 4:], atol=1e-5, rtol=1e-5
    )
    with capture_attention(mot) as rec:
        mot(xs, context=ctx)
    assert rec.names == ["attn", "cross_attn.video", "cross_attn.motion"]
    torch.testing.assert_close(rec.probs[0], probs["self"])
