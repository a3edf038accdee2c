"""Cached-prior runtime: cache == recompute, refresh / query rates, motion feedback."""

import torch

from wamlab import keys
from wamlab.models.being.inference import bench_observation
from wamlab.nn.flow import clean_estimate, time_grid


def test_cached_expert_rollout_equals_a_slow_uncached_reference(h):
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    c = pol.config
    K, N, B = c.context, c.num_inference_steps, 1
    g = torch.Generator().manual_seed(0)
    z = torch.randn(B, K, c.tokens_per_frame, c.latent_dim, generator=g)
    m = 0.05 * torch.randn(B, K, 22, generator=g)
    nz = torch.randn(B, c.future, c.tokens_per_frame, c.latent_dim, generator=g)
    nm = torch.randn(B, c.future, 22, generator=g)
    na = torch.randn(B, c.chunk_size, c.action_dim, generator=g)
    lat, st = torch.randn(B, c.tokens_per_frame, c.latent_dim, generator=g), torch.randn(B, c.state_dim, generator=g)
    prog, fb, off = torch.tensor([0.2]), 0.1 * torch.randn(B, 22, generator=g), torch.tensor([2.0])
    cache = pol.prior_rollout(z, m, ["pick"], noise=(nz, nm))
    fast = pol.expert_rollout(cache, lat, st, prog, fb, off, noise=na)

    # reference: integrate prior and expert together, recomputing everything at each step
    with torch.no_grad():
        grid = time_grid(N)
        zc, mc = pol.std_latent(z), pol.std_motion(m)
        zf, mf, a = nz.clone(), nm.clone(), na.clone()
        valid = torch.ones(B, c.window, dtype=torch.bool)
        text = pol.text_features(["pick"], B)
        for n in range(N):
            tau = grid[n].repeat(B)
            u_v, u_m, hidden, kv = pol.prior(torch.cat([zc, zf], 1), torch.cat([mc, mf], 1), tau,
                                             video_valid=valid, motion_valid=valid, text=text, keep=pol.layers)
            plan = torch.cat([m, pol.raw_motion(clean_estimate(mf, tau, u_m[:, K:]))], 1)
            obs = pol.query_obs(lat, st, prog, fb, plan, off)
            mask = pol.expert.key_mask(kv, c.chunk_size, obs.shape[1])
            u_a = pol.expert(a, tau, pol.expert.prior_kv([hidden[l] for l in pol.layers]),
                             [[x] for x in pol.expert.obs_kv(obs)], mask)
            dt = grid[n] - grid[n + 1]
            zf, mf, a = zf - u_v[:, K:] * dt, mf - u_m[:, K:] * dt, a - u_a * dt
    torch.testing.assert_close(fast, a, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(cache.motion[:, K:], pol.raw_motion(mf), rtol=1e-5, atol=1e-5)
    assert fast.abs().sum() > 0


def _loop(pol, steps):
    obs = bench_observation(pol.config)
    pol.reset()
    for _ in range(steps):
        pol.select_action(obs)
    return pol.runtime


def test_refresh_and_query_rates(h):
    pol = h.make_test_policy()
    c = pol.config  # refresh every 6 steps, a chunk every 3
    rt = _loop(pol, 14)
    assert rt.refresh_steps == [0, 6, 12]
    assert len(rt.query_ms) == 5  # steps 0, 3, 6, 9, 12
    assert c.refresh_every // c.n_action_steps == 2
    pol2 = h.make_test_policy(use_cache=False)
    rt2 = _loop(pol2, 14)
    assert rt2.refresh_steps == [0, 3, 6, 9, 12]  # recomputed at every query


def test_motion_feedback_path_changes_actions_between_refreshes(h):
    for feedback in (True, False):
        pol = h.make_test_policy(motion_feedback=feedback)
        h.randomize_zero_init(pol)
        obs = bench_observation(pol.config)
        rt = pol.runtime
        rt.reset()
        rt.observe(obs)
        rt.refresh(obs)
        outs = []
        for dz in (0.0, 0.3):
            rt.motion_frames = rt.motion_frames[:1]
            rt.step = 0
            moved = {**obs, keys.OBS_MOTION: obs[keys.OBS_MOTION].clone()}
            moved[keys.OBS_MOTION][..., 10:13] += dz  # the left hand has moved since the refresh
            rt.observe(moved)
            outs.append(rt.query(moved, generator=torch.Generator().manual_seed(0)))
        assert rt.refresh_steps == [0]  # no refresh in between: the feedback is the only change
        assert (not torch.allclose(outs[0], outs[1])) == feedback


def test_predict_action_chunk_shape_and_determinism(h):
    pol = h.make_test_policy()
    h.randomize_zero_init(pol)
    obs = bench_observation(pol.config)
    pol.reset()
    a = pol.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    pol.reset()
    b = pol.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (1, pol.config.chunk_size, pol.config.action_dim)
    assert torch.equal(a, b)
