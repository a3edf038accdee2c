"""Tests for LaST 1.0 (wamlab.models.last.model): mask, 4D-RoPE layout, routed MoE, API."""

import math

import pytest
import torch

from wamlab import keys
from wamlab.models.last.config import LaSTConfig
from wamlab.models.last.model import (
    ACTION,
    CONTEXT,
    FUTURE_LATENT,
    LATENT,
    HashTokenizer,
    LaSTPolicy,
    PatchEmbedder,
    rope_for,
    rope_positions,
    token_layout,
)
from wamlab.nn.rope import LAST_4D_BASES, MultiAxisRoPE, apply_rope, last_4d_rope
from wamlab.policy import make_policy

pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw) -> LaSTPolicy:
    torch.manual_seed(0)
    return make_policy("last", preset="test", device="cpu", **kw)


def _batch(policy: LaSTPolicy, b: int = 3, seed: int = 1) -> dict:
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    batch = {keys.OBS_STATE: torch.randn(b, 1, c.state_dim, generator=g),
             keys.ACTION: torch.randn(b, c.chunk_size, c.action_dim, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, c.chunk_size, dtype=torch.bool),
             keys.TASK: ["push the block onto the red mark"] * (b - 1) + ["close the door"]}
    for cam in c.cameras:
        batch[keys.image_key(cam)] = torch.rand(b, 1, 3, c.image_size, c.image_size, generator=g)
    n = len(c.latent_arms) * c.num_future_frames * c.latent_tokens
    batch[FUTURE_LATENT] = torch.randn(b, n, c.latent_token_dim, generator=g)
    batch[keys.pad_key(FUTURE_LATENT)] = torch.zeros(b, c.num_future_frames, dtype=torch.bool)
    return batch


def _inputs(policy, batch, seed=2):
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    b = batch[keys.ACTION].shape[0]
    tau = torch.rand(b, generator=g)
    a = torch.randn(b, c.chunk_size, c.action_dim, generator=g)
    z = torch.randn(b, c.num_latent_tokens, c.latent_in_dim, generator=g)
    return policy.encode_context(batch), tau, a, z


# ----------------------------------------------------------------------------- the mask


def test_decoupled_action_output_is_bitwise_independent_of_latent_tokens():
    p = _policy().eval()
    batch = _batch(p)
    ctx, tau, a, z = _inputs(p, batch)
    with torch.no_grad():
        v1, _, h1 = p.backbone(ctx, tau, a, z)
        v2, vz2, h2 = p.backbone(ctx, tau, a, 100.0 * torch.randn_like(z))
        v3, vz3, _ = p.backbone(ctx, tau, a, torch.zeros_like(z))
        dropped, none, _ = p.backbone(ctx, tau, a, None)
    assert torch.equal(v1, v2) and torch.equal(v1, v3) and torch.equal(h1, h2)
    assert not torch.allclose(vz2, vz3)  # the latent branch does read its inputs
    assert none is None
    torch.testing.assert_close(dropped, v1, rtol=1e-5, atol=1e-5)  # inference drops the branch


def test_coupled_mask_lets_actions_read_latents_and_forbids_dropping():
    p = _policy(mask="coupled").eval()
    batch = _batch(p)
    ctx, tau, a, z = _inputs(p, batch)
    with torch.no_grad():
        v1, _, _ = p.backbone(ctx, tau, a, z)
        v2, _, _ = p.backbone(ctx, tau, a, z + 1.0)
    assert not torch.allclose(v1, v2)
    with pytest.raises(ValueError, match="cannot be dropped"):
        p.backbone(ctx, tau, a, None)


def test_mask_rows_follow_the_branch_rule():
    p = _policy()
    m, g = p._mask_full, p._groups_full
    for qg, allowed in ((CONTEXT, {CONTEXT}), (LATENT, {CONTEXT, LATENT}), (ACTION, {CONTEXT, ACTION})):
        rows = m[g == qg]
        for kg in (CONTEXT, LATENT, ACTION):
            assert bool(rows[:, g == kg].all()) == (kg in allowed)
            assert bool(rows[:, g == kg].any()) == (kg in allowed)


def test_action_loss_gives_no_gradient_to_the_latent_branch():
    p = _policy()
    batch = _batch(p)
    ctx, tau, a, z = _inputs(p, batch)
    z.requires_grad_(True)
    v_a, _, _ = p.backbone(ctx, tau, a, z)
    v_a.square().sum().backward()
    assert torch.count_nonzero(z.grad) == 0
    for i, blk in enumerate(p.blocks):
        for prm in blk.ffn.experts["latent"].parameters():
            assert prm.grad is None or torch.count_nonzero(prm.grad) == 0
        # the last block's context outputs feed nothing, so its context expert gets none either
        for name in ("context", "action") if i < len(p.blocks) - 1 else ("action",):
            assert any(prm.grad is not None and torch.count_nonzero(prm.grad) > 0
                       for prm in blk.ffn.experts[name].parameters())
    for prm in list(p.latent_in.parameters()) + list(p.latent_head.parameters()):
        assert prm.grad is None or torch.count_nonzero(prm.grad) == 0


# ----------------------------------------------------------------------------- routed MoE


def test_routed_moe_sends_each_group_through_its_expert_only():
    p = _policy()
    blk = p.blocks[0]
    g = p._groups_full
    x = torch.randn(2, g.shape[0], p.config.dim)
    out = blk.ffn(x, g)
    for gid, name in enumerate(("context", "latent", "action")):
        torch.testing.assert_close(out[:, g == gid], blk.ffn.experts[name](x[:, g == gid]), rtol=0, atol=0)
    # gradient of the action tokens' output reaches only the action expert
    out[:, g == ACTION].sum().backward()
    grads = {n: sum(float(q.grad.abs().sum()) for q in e.parameters() if q.grad is not None)
             for n, e in blk.ffn.experts.items()}
    assert grads["context"] == 0.0 and grads["latent"] == 0.0 and grads["action"] > 0.0


def test_dense_ffn_matches_the_moe_parameter_count():
    moe, dense = _policy(), _policy(ffn="dense")
    n_moe = sum(q.numel() for q in moe.blocks[0].ffn.parameters())
    n_dense = sum(q.numel() for q in dense.blocks[0].ffn.parameters())
    assert abs(n_moe - n_dense) / n_moe < 0.05  # 3 experts vs one FFN of 3x the width (biases differ)


# ----------------------------------------------------------------------------- 4D-RoPE


def _reference_rope(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """RoFormer Eq. 13-15 with explicit 2x2 rotations, one pair at a time (slow, obvious)."""
    out = x.clone().double()
    d = x.shape[-1]
    for n in range(x.shape[-2]):
        for i in range(d // 2):
            th = float(pos[n]) * base ** (-2.0 * i / d)
            c, s = math.cos(th), math.sin(th)
            a, b = x[..., n, 2 * i].double(), x[..., n, 2 * i + 1].double()
            out[..., n, 2 * i], out[..., n, 2 * i + 1] = a * c - b * s, a * s + b * c
    return out


def test_4d_rope_with_only_the_sequence_axis_equals_1d_rope():
    hd, n = 16, 7
    rope = last_4d_rope(hd)
    ds = rope.axis_dims[0]
    seq = torch.arange(n) * 3
    pos = torch.stack([seq, torch.zeros(n), torch.zeros(n), torch.zeros(n)], -1)
    q, k = torch.randn(1, 2, n, hd, dtype=torch.float64), torch.randn(1, 2, n, hd, dtype=torch.float64)
    cos, sin = rope(pos)
    q4, k4 = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
    # 1D RoPE (base 1e6) on the sequence subspace, identity on the others
    q1 = torch.cat([_reference_rope(q[..., :ds], seq, LAST_4D_BASES[0]), q[..., ds:]], -1)
    k1 = torch.cat([_reference_rope(k[..., :ds], seq, LAST_4D_BASES[0]), k[..., ds:]], -1)
    torch.testing.assert_close(q4.double(), q1, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(q4 @ k4.transpose(-1, -2), q1 @ k1.transpose(-1, -2), rtol=1e-5, atol=1e-5)
    # and the "1d" ablation is a single full-width sequence RoPE
    one = rope_for(LaSTConfig.from_preset("test", rope="1d"))
    hd1 = one.head_dim
    x = torch.randn(1, 1, n, hd1, dtype=torch.float64)
    c1, s1 = one(seq)
    torch.testing.assert_close(apply_rope(x, c1, s1).double(), _reference_rope(x, seq, 1e6), rtol=1e-5, atol=1e-5)


def test_4d_logits_depend_only_on_coordinate_differences():
    rope = MultiAxisRoPE(16, (4, 4, 4, 4), LAST_4D_BASES)
    pos = torch.randint(0, 9, (6, 4))
    q, k = torch.randn(1, 1, 6, 16, dtype=torch.float64), torch.randn(1, 1, 6, 16, dtype=torch.float64)

    def logits(p):
        c, s = rope(p)
        return apply_rope(q, c, s) @ apply_rope(k, c, s).transpose(-1, -2)

    torch.testing.assert_close(logits(pos), logits(pos + torch.tensor([5, 2, 3, 1])), rtol=1e-4, atol=1e-4)


def test_token_layout_allocates_coordinates_as_section_iii_c1():
    c = LaSTConfig.from_preset("test")
    lay = token_layout(c)
    kinds, co = lay.kinds, lay.coords
    text = [i for i, k in enumerate(kinds) if k == "text"]
    assert len(text) == c.max_text_len and (co[text, 1:] == 0).all() and co[text, 0].tolist() == list(range(len(text)))
    img = [i for i, k in enumerate(kinds) if k == "image"]
    g = c.grid
    per = [img[v * g * g:(v + 1) * g * g] for v in range(len(c.cameras))]
    for idx in per:
        assert len(set(co[idx, 0].tolist())) == 1 and (co[idx, 3] == 0).all()  # one n and tau = 0 per image
        assert sorted(map(tuple, co[idx, 1:3].tolist())) == [(y, x) for y in range(g) for x in range(g)]
    assert co[per[0][0], 0] != co[per[1][0], 0]
    lat = [i for i, k in enumerate(kinds) if k == "latent"]
    assert sorted(set(co[lat, 3].tolist())) == list(c.future_offsets)
    act = [i for i, k in enumerate(kinds) if k == "action"]
    assert len(set(co[act, 0].tolist())) == 1 and co[act, 3].tolist() == list(range(1, c.chunk_size + 1))
    assert (lay.groups[lay.context] == CONTEXT).all() and (lay.groups[lay.latent] == LATENT).all()
    assert (lay.groups[lay.action] == ACTION).all()
    # dropping the latent group leaves every other coordinate unchanged
    drop = token_layout(c, include_latent=False)
    keep = lay.groups != LATENT
    assert torch.equal(drop.coords, co[keep]) and drop.n_latent == 0


@pytest.mark.parametrize("mode", ["4d", "3d", "2d", "1d"])
def test_every_token_slot_has_a_distinct_position(mode):
    c = LaSTConfig.from_preset("test", rope=mode)
    for include in (True, False):
        pos = rope_positions(c, token_layout(c, include_latent=include))
        assert pos.shape[1] == {"4d": 4, "3d": 3, "2d": 2, "1d": 1}[mode]
        assert len({tuple(r) for r in pos.tolist()}) == pos.shape[0]
    full = rope_positions(c, token_layout(c))
    drop = rope_positions(c, token_layout(c, include_latent=False))
    assert torch.equal(drop, full[token_layout(c).groups != LATENT])


# ----------------------------------------------------------------------------- API


def test_forward_loss_is_action_plus_weighted_latent_and_ignores_padded_frames():
    p = _policy(lambda_lat=0.5)
    batch = _batch(p)
    torch.manual_seed(5)
    loss, m = p(batch)
    assert set(m) == {"loss", "action", "latent"}
    assert math.isclose(m["loss"], m["action"] + 0.5 * m["latent"], rel_tol=1e-5)
    # a padded future frame is not supervised: changing its target leaves the loss unchanged
    batch[keys.pad_key(FUTURE_LATENT)][:, -1] = True
    torch.manual_seed(5)
    l1, m1 = p(batch)
    c = p.config
    z = batch[FUTURE_LATENT].view(3, len(c.latent_arms), c.num_future_frames, c.latent_tokens, -1)
    z[:, :, -1] += 50.0
    torch.manual_seed(5)
    l2, m2 = p(batch)
    assert m1["latent"] == m2["latent"] and m1["action"] == m2["action"]
    z[:, :, 0] += 50.0
    torch.manual_seed(5)
    _, m3 = p(batch)
    assert m3["latent"] > 10 * m1["latent"]


def test_none_target_has_no_latent_branch_and_trains_on_actions_only():
    p = _policy(latent_target="none")
    assert p.latent_in is None and p.layout_full.n_latent == 0
    loss, m = p(_batch(p))
    assert set(m) == {"loss", "action"} and m["loss"] == m["action"]


def test_predict_action_chunk_shapes_and_dropping_latents_matches_keeping_them():
    p = _policy().eval()
    batch = _batch(p)
    obs = {k: v for k, v in batch.items() if k.startswith("observation") or k == keys.TASK}
    noise = torch.randn(3, p.config.chunk_size, p.config.action_dim)
    a_drop = p.predict_action_chunk(obs, noise=noise)
    out = p.sample(obs, noise=noise, keep_latent=True)
    assert a_drop.shape == (3, p.config.chunk_size, p.config.action_dim)
    torch.testing.assert_close(out["action"], a_drop, rtol=1e-4, atol=1e-5)
    c = p.config
    assert out["latent"].shape == (3, len(c.latent_arms), c.num_future_frames, c.latent_tokens, c.latent_token_dim)
    assert out["action_hidden"].shape == (3, c.chunk_size, c.dim)
    p.reset()
    one = {k: (v[:1] if torch.is_tensor(v) else v[:1]) for k, v in obs.items()}
    assert p.select_action(one).shape == (1, c.action_dim)


def test_training_reduces_the_loss_on_a_fixed_batch():
    p = _policy()
    batch = _batch(p, b=4)
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    torch.manual_seed(0)
    losses = []
    for _ in range(80):
        loss, m = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(m["loss"])
    assert sum(losses[-10:]) < 0.7 * sum(losses[:10])


def test_group_latents_round_trip_and_shape_check():
    p = _policy()
    c = p.config
    z = torch.randn(2, len(c.latent_arms) * c.num_future_frames * c.latent_tokens, c.latent_token_dim)
    g = p.group_latents(z)
    assert g.shape == (2, c.num_latent_tokens, c.latent_in_dim)
    assert torch.equal(p.ungroup_latents(g).reshape(z.shape), z)
    with pytest.raises(ValueError, match="future.latent"):
        p.group_latents(z[:, 1:])


def test_patch_embedder_tokens_see_only_their_patch():
    emb = PatchEmbedder(8, 8, 4, 16)
    x = torch.rand(1, 3, 16, 16)
    t0 = emb(x)
    x2 = x.clone()
    x2[..., :8, :8] += 1.0  # top-left patch only
    t1 = emb(x2)
    changed = (t1 - t0).abs().sum(-1)[0] > 0
    assert t0.shape == (1, 4, 8) and changed.tolist() == [True, False, False, False]


def test_hash_tokenizer_is_deterministic_and_pads():
    tok = HashTokenizer(50, 4)
    ids, valid = tok(["Push the block", "push THE block onto the mark"])
    assert ids[0, :3].tolist() == ids[1, :3].tolist() and ids[0, 3] == 0 and valid.sum(1).tolist() == [3, 4]
    assert ((ids > 0) == valid).all() and int(ids.max()) < 50


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="latent_target"):
        LaSTConfig.from_preset("test", latent_target="video")
    with pytest.raises(ValueError, match="num_future_frames"):
        LaSTConfig.from_preset("test", num_future_frames=3)
    with pytest.raises(ValueError, match="rope"):
        LaSTConfig.from_preset("test", rope="5d")
    with pytest.raises(ValueError, match="latent_group"):
        LaSTConfig.from_preset("test", latent_group=3)
    cpu, paper = LaSTConfig.from_preset("cpu"), LaSTConfig.from_preset("paper")
    assert cpu.future_offsets == (2, 4, 6, 8) == paper.future_offsets
    assert (paper.dim, paper.n_layers, paper.latent_tokens, paper.latent_group) == (2048, 20, 16, 1)
    assert cpu.lambda_lat == 0.1 and cpu.num_inference_steps == 4 and cpu.mask == "decoupled"
