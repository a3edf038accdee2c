"""The future-conditioned action expert: one-way connection, frozen prior, post-training loss."""

import torch

from wamlab import keys
from wamlab.models.being import data as bd
from wamlab.nn.flow import interpolate, velocity_target


def test_frozen_prior_gets_no_gradient_from_the_action_loss_and_unfrozen_does(h):
    for freeze in (True, False):
        pol = h.make_test_policy(freeze_prior=freeze, lambda_action=1.0)
        h.randomize_zero_init(pol)
        batch = h.make_batch(pol.config, b=3)
        batch[bd.WINDOW_LATENTS].requires_grad_(True)
        pol.zero_grad()
        x = pol.prior_inputs(batch)
        tau = torch.full((3,), 0.4)
        K = pol.config.context
        _, _, hidden, kv = pol.prior(x["z"], x["m"], tau, video_valid=x["video_valid"],
                                     motion_valid=x["motion_valid"], text=pol.text_features(batch[keys.TASK], 3),
                                     keep=pol.layers)
        plan = x["m_raw"].detach()
        a0, eps = batch[keys.ACTION], torch.randn_like(batch[keys.ACTION])
        l_a = pol._action_loss(batch, hidden, kv, tau, plan, interpolate(a0, eps, tau), velocity_target(a0, eps),
                               batch[keys.pad_key(keys.ACTION)])
        l_a.backward()
        prior_grad = sum(float(p.grad.abs().sum()) for p in pol.prior.parameters() if p.grad is not None)
        expert_grad = sum(float(p.grad.abs().sum()) for p in pol.expert.parameters() if p.grad is not None)
        assert expert_grad > 0
        if freeze:
            assert all(not p.requires_grad for p in pol.prior.parameters())
            assert prior_grad == 0.0
            assert batch[bd.WINDOW_LATENTS].grad is None  # no path back through the prior at all
        else:
            assert prior_grad > 0  # L_A(theta, phi) also trains the prior (paper §3.4)
            assert K >= 1


def test_prior_outputs_do_not_depend_on_the_expert_inputs(h):
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    c = pol.config
    g = torch.Generator().manual_seed(0)
    z = torch.randn(1, c.context, c.tokens_per_frame, c.latent_dim, generator=g)
    m = torch.zeros(1, c.context, 22)
    m[..., 2] = 1.2
    noise = (torch.randn(1, c.future, c.tokens_per_frame, c.latent_dim, generator=g),
             torch.randn(1, c.future, 22, generator=g))
    cache = pol.prior_rollout(z, m, ["pick the cup"], noise=noise)
    # run the expert with very different observations / action noise, then the prior again
    for s in range(3):
        pol.expert_rollout(cache, 10 * torch.randn(1, c.tokens_per_frame, c.latent_dim),
                           torch.randn(1, c.state_dim) * (s + 1), torch.tensor([0.9]),
                           torch.randn(1, 22), torch.tensor([float(s)]))
    cache2 = pol.prior_rollout(z, m, ["pick the cup"], noise=noise)
    torch.testing.assert_close(cache.latents, cache2.latents, rtol=0, atol=0)
    torch.testing.assert_close(cache.motion, cache2.motion, rtol=0, atol=0)
    for kv1, kv2 in zip(cache.kv, cache2.kv):
        for (k1, v1), (k2, v2) in zip(kv1, kv2):
            assert torch.equal(k1, k2) and torch.equal(v1, v2)
    # and the expert's action does depend on its observation
    a1 = pol.expert_rollout(cache, torch.zeros(1, c.tokens_per_frame, c.latent_dim), torch.zeros(1, c.state_dim),
                            torch.tensor([0.1]), torch.zeros(1, 22), torch.tensor([0.0]), noise=torch.zeros(1, 8, 16))
    a2 = pol.expert_rollout(cache, torch.zeros(1, c.tokens_per_frame, c.latent_dim), torch.ones(1, c.state_dim),
                            torch.tensor([0.1]), torch.zeros(1, 22), torch.tensor([0.0]), noise=torch.zeros(1, 8, 16))
    assert not torch.allclose(a1, a2)


def test_prior_forward_is_unchanged_by_the_expert_tokens_in_training(h):
    # the post-training forward's prior losses do not change when only action/obs inputs change
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    b1 = h.make_batch(pol.config, b=2, seed=0)
    b2 = dict(b1)
    b2[keys.ACTION] = b1[keys.ACTION] + 3.0
    b2[keys.OBS_STATE] = -b1[keys.OBS_STATE]
    b2[bd.QUERY_LATENT] = b1[bd.QUERY_LATENT] * 2
    torch.manual_seed(3)
    _, m1 = pol(b1)
    torch.manual_seed(3)
    _, m2 = pol(b2)
    for k in ("video", "motion", "traj", "local_vel"):
        assert m1[k] == m2[k], k
    assert m1["action"] != m2["action"]


def test_connected_layers_read_the_states_before_those_layers(h):
    pol = h.make_test_policy(prior_layers=3, expert_layers=2, connected_layers=(1, 3))
    h.randomize_zero_init(pol)
    c = pol.config
    z = torch.randn(1, c.window, c.tokens_per_frame, c.latent_dim)
    m = torch.randn(1, c.window, 22)
    valid = torch.ones(1, c.window, dtype=torch.bool)
    text = pol.text_features(["x"], 1)
    tau = torch.full((1,), 0.5)
    _, _, hidden, _ = pol.prior(z, m, tau, video_valid=valid, motion_valid=valid, text=text, keep=(1, 3))
    # layer 1's input is the embedding; layer 3's input is the output of block 2
    p = pol.prior
    pos = p.time_pos
    hv = p.video_in(z) + pos[None, :, None] + p.slot_embed + p.type_embed[0]
    hm = p.motion_in(m) + pos[None] + p.type_embed[1]
    torch.testing.assert_close(hidden[1], torch.cat([hv.flatten(1, 2), hm], 1))
    xs = {"video": hv.flatten(1, 2), "motion": hm}
    mask, _ = p.attention_mask(valid, valid)
    cond = p.time_embed(tau)
    ctx = p.text_proj(text[0])
    for blk in p.blocks[:2]:
        xs = blk(xs, cond=cond, mask=mask, context=ctx, context_mask=text[1])
    torch.testing.assert_close(hidden[3], torch.cat([xs["video"], xs["motion"]], 1))
