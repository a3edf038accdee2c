"""L_traj / L_local-vel (App. A.3) against a direct numpy computation; the plan features."""

import numpy as np
import torch

from wamlab.models.being import data as bd
from wamlab.models.being.model import geometry_losses, plan_features
from wamlab.sim.motion import local_vel_loss, traj_loss


def _g_numpy(m):
    """Decoded head position by an explicit loop over frames (App. A.3's g)."""
    T = m.shape[0]
    psi, p = 0.0, np.zeros(2)
    out = np.zeros((T, 3))
    for t in range(T):
        psi_prev = psi
        psi = psi + m[t, 3]
        c, s = np.cos(psi_prev), np.sin(psi_prev)
        p = p + np.array([c * m[t, 0] - s * m[t, 1], s * m[t, 0] + c * m[t, 1]])
        out[t] = [p[0], p[1], m[t, 2]]
    return out


def _ref_losses(m_hat, m, valid, K):
    """Omega_M = valid future frames; Omega_M^D = future frames t with b_t and b_{t-1}."""
    num_t, n_t, num_v, n_v = 0.0, 0, 0.0, 0
    for b in range(m.shape[0]):
        gh, gt = _g_numpy(m_hat[b]), _g_numpy(m[b])
        for t in range(K, m.shape[1]):
            if valid[b, t]:
                num_t += np.linalg.norm(gh[t] - gt[t])
                n_t += 1
            if valid[b, t] and valid[b, t - 1]:
                dh = m_hat[b, t, 10:22] - m_hat[b, t - 1, 10:22]
                dt = m[b, t, 10:22] - m[b, t - 1, 10:22]
                num_v += np.sum((dh - dt) ** 2)
                n_v += 1
    return num_t / max(n_t, 1), num_v / (max(n_v, 1) * 12)


def test_geometry_losses_match_numpy():
    rng = np.random.default_rng(0)
    B, T, K = 3, 7, 3
    m = rng.normal(0, 0.1, (B, T, 22))
    m_hat_f = m[:, K:] + rng.normal(0, 0.05, (B, T - K, 22))
    valid = np.ones((B, T), bool)
    valid[1, 5:] = False  # padded frames
    valid[2, :] = False  # a video-only sample
    lt, lv = geometry_losses(torch.tensor(m_hat_f), torch.tensor(m), K, torch.tensor(valid))
    m_hat = np.concatenate([m[:, :K], m_hat_f], 1)
    rt, rv = _ref_losses(m_hat, m, valid, K)
    assert abs(float(lt) - rt) < 1e-10 and abs(float(lv) - rv) < 1e-10
    assert rt > 0 and rv > 0
    # the shared functions with an explicit mask, against numpy too
    mask = valid.copy()
    got = traj_loss(torch.tensor(m_hat), torch.tensor(m), torch.tensor(mask))
    ref = np.mean([np.linalg.norm(_g_numpy(m_hat[b])[t] - _g_numpy(m[b])[t])
                   for b in range(B) for t in range(T) if mask[b, t]])
    assert abs(float(got) - ref) < 1e-10
    got = local_vel_loss(torch.tensor(m_hat), torch.tensor(m), torch.tensor(mask))
    pairs = [(b, t) for b in range(B) for t in range(1, T) if mask[b, t] and mask[b, t - 1]]
    ref = sum(np.sum(((m_hat[b, t, 10:] - m_hat[b, t - 1, 10:]) - (m[b, t, 10:] - m[b, t - 1, 10:])) ** 2)
              for b, t in pairs) / (len(pairs) * 12)
    assert abs(float(got) - ref) < 1e-10


def test_geometry_losses_are_zero_for_the_true_motion_and_empty_sets():
    rng = np.random.default_rng(1)
    m = torch.tensor(rng.normal(0, 0.1, (2, 6, 22)))
    lt, lv = geometry_losses(m[:, 2:].clone(), m, 2, torch.ones(2, 6, dtype=torch.bool))
    assert float(lt) == 0.0 and float(lv) == 0.0
    lt, lv = geometry_losses(m[:, 2:] + 1, m, 2, torch.zeros(2, 6, dtype=torch.bool))
    assert float(lt) == 0.0 and float(lv) == 0.0


def test_plan_features_at_a_prior_frame_equal_the_feedback_observation(h):
    # the feedback compares like with like: observed kinematics at q (data.feedback_obs) and
    # the plan's at q (model.plan_features) agree exactly when the plan is the true motion
    kp = h.walk_keypoints(40)
    K, d = 3, 4
    idx = np.arange(0, 4 * 9, d)  # a window of 9 prior frames, r = frame 8
    win = bd.select_keypoints(kp, idx)
    m = torch.tensor(bd.window_motion(win), dtype=torch.float64)[None]
    for j in range(K - 1, 9):  # query at prior frame j (offset (j - K + 1) * d)
        q = idx[j]
        fb = bd.feedback_obs(bd.select_keypoints(win, range(K)), bd.select_keypoints(kp, [q]))
        frac = torch.tensor([float(j)])
        pf = plan_features(m, frac)[0].numpy()
        np.testing.assert_allclose(fb, pf, atol=1e-5)
    # between frames: linear interpolation of the two neighbours
    a, b = plan_features(m, torch.tensor([4.0])), plan_features(m, torch.tensor([5.0]))
    torch.testing.assert_close(plan_features(m, torch.tensor([4.25])), 0.75 * a + 0.25 * b)
