"""The MoT prior: chunk mask, tied weights = dense block, per-modality loss masking."""

import torch

from wamlab.nn.attention import capture_attention, chunk_mask_from_flags
from wamlab.nn.mot import MoTBlock
from wamlab.nn.transformer import TransformerBlock


def _prior_inputs(pol, b=2, seed=0):
    c = pol.config
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, c.window, c.tokens_per_frame, c.latent_dim, generator=g)
    m = torch.randn(b, c.window, 22, generator=g)
    valid = torch.ones(b, c.window, dtype=torch.bool)
    text = pol.text_features(["pick the cup"] * b, b)
    return z, m, valid, text


def test_chunk_mask_forbids_context_to_future_attention_on_the_probabilities(h):
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    c = pol.config
    z, m, valid, text = _prior_inputs(pol)
    with capture_attention(pol.prior, include=lambda n: n.endswith(".attn")) as rec:
        pol.prior(z, m, torch.full((2,), 0.5), video_valid=valid, motion_valid=valid, text=text)
    assert len(rec) == c.prior_layers
    fut = pol.prior.is_future
    assert int(fut.sum()) == c.future * (c.tokens_per_frame + 1)
    for r in rec:
        p = r.probs  # [B, H, N, N]
        assert torch.all(p[:, :, ~fut][:, :, :, fut] == 0)  # history rows never see future columns
        assert torch.all(p[:, :, ~fut][:, :, :, ~fut].sum(-1) > 0.999)
        assert torch.all(p[:, :, fut][:, :, :, ~fut].sum(-1) > 0)  # future rows see the history
        assert torch.all(p[:, :, fut][:, :, :, fut].sum(-1) > 0)  # ... and each other


def test_context_outputs_do_not_depend_on_the_future_tokens(h):
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    K = pol.config.context
    z, m, valid, text = _prior_inputs(pol)
    z2, m2 = z.clone(), m.clone()
    z2[:, K:] += 5.0
    m2[:, K:] -= 3.0
    tau = torch.full((2,), 0.3)
    a = pol.prior(z, m, tau, video_valid=valid, motion_valid=valid, text=text, keep=(2,))
    b = pol.prior(z2, m2, tau, video_valid=valid, motion_valid=valid, text=text, keep=(2,))
    torch.testing.assert_close(a[0][:, :K], b[0][:, :K], rtol=0, atol=1e-5)
    torch.testing.assert_close(a[1][:, :K], b[1][:, :K], rtol=0, atol=1e-5)
    assert not torch.allclose(a[0][:, K:], b[0][:, K:])  # the future does depend on its tokens


def test_mot_block_with_tied_weights_equals_the_dense_block_under_the_prior_mask(h):
    torch.manual_seed(0)
    d, nv, nm = 32, 10, 4
    dense = TransformerBlock(d, 4, ffn_ratio=4.0, cond_dim=d, context_dim=24)
    with torch.no_grad():
        for p in dense.parameters():
            p.add_(0.05 * torch.randn_like(p))  # adaLN-Zero starts at zero: make it non-trivial
    mot = MoTBlock.from_dense(dense, ("video", "motion"))
    x = torch.randn(2, nv + nm, d)
    cond, ctx = torch.randn(2, d), torch.randn(2, 5, 24)
    flags = torch.tensor([False] * 4 + [True] * 6 + [False, False, True, True])
    mask = chunk_mask_from_flags(flags).unsqueeze(0) & torch.tensor(
        [[True] * 14, [True] * 10 + [False] * 4])[:, None, :]
    want = dense(x, cond=cond, mask=mask, context=ctx)
    got = mot({"video": x[:, :nv], "motion": x[:, nv:]}, cond=cond, mask=mask, context=ctx)
    torch.testing.assert_close(torch.cat([got["video"], got["motion"]], 1), want, rtol=1e-5, atol=1e-5)


def _grads(pol):
    return {n: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for n, p in pol.named_parameters()}


def test_video_only_samples_give_zero_motion_loss_and_no_motion_gradient(h):
    pol = h.make_test_policy(stage="pretrain")
    h.randomize_zero_init(pol)
    batch = h.make_batch(pol.config, b=3, motion=[False, False, False])
    batch["being.window_motion"].requires_grad_(True)
    loss, met = pol(batch)
    assert met["motion"] == 0.0 and met["traj"] == 0.0 and met["local_vel"] == 0.0 and met["geom"] == 0.0
    assert met["video"] > 0
    loss.backward()
    assert batch["being.window_motion"].grad is None or torch.all(batch["being.window_motion"].grad == 0)
    g = _grads(pol)
    motion_params = [n for n in g if n.startswith("prior.motion_out") or n.startswith("prior.motion_in")
                     or ".motion." in n or n.endswith(".motion")]
    assert motion_params
    for n in motion_params:
        assert torch.all(g[n] == 0), n  # masked keys + masked loss: exactly no gradient
    assert g["prior.video_out.weight"].abs().sum() > 0


def test_motion_only_samples_give_zero_video_loss_and_no_video_gradient(h):
    pol = h.make_test_policy(stage="pretrain")
    h.randomize_zero_init(pol)
    batch = h.make_batch(pol.config, b=3, video=[False, False, False])
    batch["being.window_latents"].requires_grad_(True)
    loss, met = pol(batch)
    assert met["video"] == 0.0 and met["motion"] > 0 and met["traj"] > 0
    loss.backward()
    assert batch["being.window_latents"].grad is None or torch.all(batch["being.window_latents"].grad == 0)
    g = _grads(pol)
    video_params = [n for n in g if n.startswith("prior.video_") or ".video." in n or n.endswith(".video")
                    or n == "prior.slot_embed"]
    assert len(video_params) > 5
    for n in video_params:
        assert torch.all(g[n] == 0), n
    assert g["prior.motion_out.weight"].abs().sum() > 0


def test_mixed_batch_losses_average_over_the_available_modality_only(h):
    # sample 0 paired, 1 video-only, 2 motion-only: L_V is the mean error of samples 0 and 1,
    # L_M that of samples 0 and 2 (recomputed here from the same tau and noise draws)
    pol = h.make_test_policy(stage="pretrain")
    h.randomize_zero_init(pol)
    c, K = pol.config, pol.config.context
    batch = h.make_batch(c, b=3, video=[True, True, False], motion=[True, False, True])
    torch.manual_seed(5)
    _, met = pol(batch)
    x = pol.prior_inputs(batch)
    torch.manual_seed(5)
    tau = torch.rand(3)
    eps_z, eps_m = torch.randn_like(x["z"][:, K:]), torch.randn_like(x["m"][:, K:])
    z_in = torch.cat([x["z"][:, :K], (1 - tau[:, None, None, None]) * x["z"][:, K:] + tau[:, None, None, None] * eps_z], 1)
    m_in = torch.cat([x["m"][:, :K], (1 - tau[:, None, None]) * x["m"][:, K:] + tau[:, None, None] * eps_m], 1)
    with torch.no_grad():
        u_v, u_m, _, _ = pol.prior(z_in, m_in, tau, video_valid=x["video_valid"], motion_valid=x["motion_valid"],
                                   text=pol.text_features(batch["task"], 3))
    ev = ((u_v[:, K:] - (eps_z - x["z"][:, K:])) ** 2).flatten(1).mean(1)
    em = ((u_m[:, K:] - (eps_m - x["m"][:, K:])) ** 2).flatten(1).mean(1)
    assert abs(met["video"] - float(ev[:2].mean())) < 1e-5
    assert abs(met["motion"] - float(em[[0, 2]].mean())) < 1e-5
    assert abs(met["video"] - float(ev.mean())) > 1e-4  # sample 2's (masked) error would change it
