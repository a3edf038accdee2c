"""Training windows: frame layout, padding, query offsets, window-canonical motion, pooling."""

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.models.being import data as bd
from wamlab.sim.embodiment import Keypoints
from wamlab.sim.motion import decode_head_position, encode_motion


def _episode(T=30, seed=0, h=None, actions=True):
    kp = h.walk_keypoints(T, seed)
    lat = np.arange(T, dtype=np.float32)[:, None, None] * np.ones((1, 2, 3), np.float32)  # latent = frame id
    act = np.arange(T, dtype=np.float32)[:, None] * np.ones((1, 4), np.float32) if actions else None
    st = np.arange(T, dtype=np.float32)[:, None] * np.ones((1, 5), np.float32) if actions else None
    return bd.Episode(latents=lat, keypoints=kp, state=st, action=act, task="walk", length=T)


def _windows(eps, **kw):
    args = dict(context=3, future=4, decimation=2, horizon=5, query_offsets=(0, 3), progress_horizon=20,
                latent_shape=(2, 3), state_dim=5, action_dim=4)
    args.update(kw)
    return bd.BeingWindows(eps, **args)


def test_window_frames_query_and_action_chunk_alignment(h):
    w = _windows([_episode(h=h)])
    assert len(w) == 30 * 2
    i = int(np.flatnonzero((w.index[:, 1] == 10) & (w.index[:, 2] == 3))[0])
    s = w[i]
    np.testing.assert_array_equal(s[bd.WINDOW_LATENTS][:, 0, 0].numpy(), [6, 8, 10, 12, 14, 16, 18])
    assert not s[bd.WINDOW_PAD].any()
    assert float(s[bd.QUERY_OFFSET]) == 3.0 and float(s[bd.QUERY_LATENT][0, 0]) == 13
    np.testing.assert_array_equal(s[keys.ACTION][:, 0].numpy(), [13, 14, 15, 16, 17])
    assert float(s[keys.OBS_STATE][0]) == 13 and abs(float(s[bd.PROGRESS]) - 13 / 20) < 1e-7
    assert s[keys.MASK_VIDEO] and s[keys.MASK_MOTION] and s[keys.MASK_ACTION]


def test_window_padding_at_both_ends(h):
    w = _windows([_episode(h=h)])
    first = w[0]  # r = 0: context frames before the start repeat frame 0 (valid, like WindowDataset)
    np.testing.assert_array_equal(first[bd.WINDOW_LATENTS][:, 0, 0].numpy(), [0, 0, 0, 2, 4, 6, 8])
    assert not first[bd.WINDOW_PAD].any()
    i = int(np.flatnonzero((w.index[:, 1] == 27) & (w.index[:, 2] == 3))[0])
    s = w[i]
    np.testing.assert_array_equal(s[bd.WINDOW_PAD].numpy(), [False, False, False, False, True, True, True])
    assert float(s[bd.QUERY_OFFSET]) == 2.0  # q = min(r + k, T - 1)
    np.testing.assert_array_equal(s[keys.pad_key(keys.ACTION)].numpy(), [False, True, True, True, True])


def test_video_only_and_motion_only_streams(h):
    ep = _episode(h=h, actions=False)
    w = _windows([ep.without(motion=True), ep.without(video=True)])
    assert len(w) == 60  # no actions: one query offset per window start
    v, m = w[5], w[35]
    assert v[keys.MASK_VIDEO] and not v[keys.MASK_MOTION] and not v[keys.MASK_ACTION]
    assert torch.all(v[bd.WINDOW_MOTION] == 0) and torch.all(v[bd.FEEDBACK] == 0)
    assert m[keys.MASK_MOTION] and not m[keys.MASK_VIDEO] and torch.all(m[bd.WINDOW_LATENTS] == 0)
    assert torch.all(m[keys.pad_key(keys.ACTION)])


def test_window_motion_is_reencoded_at_the_prior_rate_and_canonical(h):
    kp = h.walk_keypoints(40, seed=3)
    ep_m = encode_motion(kp)  # control-rate motion as the dataset stores it
    rec = bd.episode_keypoints(ep_m)
    idx = np.arange(4, 40, 4)
    m = bd.window_motion(bd.select_keypoints(rec, idx))
    direct = encode_motion(bd.select_keypoints(kp, idx))
    np.testing.assert_allclose(m, direct, atol=1e-5)
    # the window's head path is the true 5 Hz path from its first frame, rotation/shift invariant
    yaw = 0.7
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    off = np.array([2.0, -1.0, 0.0])
    moved = Keypoints(head_pos=kp.head_pos @ R.T + off, head_rot=R @ kp.head_rot, hands=kp.hands @ R.T + off,
                      feet=kp.feet @ R.T + off)
    np.testing.assert_allclose(bd.window_motion(bd.select_keypoints(moved, idx)), m, atol=1e-5)
    g = decode_head_position(m.astype(np.float64))
    true = kp.head_pos[idx] - [kp.head_pos[idx[0], 0], kp.head_pos[idx[0], 1], 0]
    np.testing.assert_allclose(np.linalg.norm(g[:, :2], axis=1), np.linalg.norm(true[:, :2], axis=1), atol=1e-5)


class _FakeEncoder(torch.nn.Module):
    """Tokens = [mean pixel, pixel of each 2x2 cell] of a 4x4 image: easy to pool by hand."""

    def forward(self, x):
        x = x.float()
        cells = torch.nn.functional.avg_pool2d(x, 2).flatten(2).transpose(1, 2)  # [B, 4, 3]
        return torch.cat([x.mean((2, 3))[:, None], cells], 1)


def test_encode_frames_pools_the_patch_grid():
    imgs = np.random.default_rng(0).integers(0, 255, (3, 4, 4, 3), dtype=np.uint8)
    out = bd.encode_frames(_FakeEncoder(), imgs, pool=1)
    x = torch.from_numpy(imgs.transpose(0, 3, 1, 2)).float()
    assert out.shape == (3, 2, 3)
    torch.testing.assert_close(out[:, 0], x.mean((2, 3)))
    torch.testing.assert_close(out[:, 1], x.mean((2, 3)))  # mean of the 4 cells = image mean
    full = bd.encode_frames(_FakeEncoder(), imgs, pool=2)
    torch.testing.assert_close(full[:, 1:], torch.nn.functional.avg_pool2d(x, 2).flatten(2).transpose(1, 2))


def test_query_latent_is_the_query_frame_pooled_to_the_expert_grid(h):
    """``query_pool``: the expert's current-frame latent is that frame's unpooled encoder
    tokens pooled to its own grid, written out by hand here (a 4 x 4 grid -> 2 x 2 means)."""
    T, D = 30, 3
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(T, 1 + 16, D)).astype(np.float32)
    ep = _episode(h=h)
    ep.tokens = tokens
    w = _windows([ep], query_pool=2)
    i = int(np.flatnonzero((w.index[:, 1] == 10) & (w.index[:, 2] == 3))[0])
    got = w[i][bd.QUERY_LATENT].numpy()
    q = 13
    grid = tokens[q, 1:].reshape(4, 4, D)
    want = [tokens[q, 0]] + [grid[2 * r:2 * r + 2, 2 * c:2 * c + 2].mean((0, 1)) for r in range(2) for c in range(2)]
    np.testing.assert_allclose(got, np.stack(want), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(w[i][bd.WINDOW_LATENTS][:, 0, 0].numpy(), [6, 8, 10, 12, 14, 16, 18])  # the prior's own
    assert _windows([ep])[i][bd.QUERY_LATENT].shape == (2, D)  # without query_pool: the prior's pooled latents
    no_video = _windows([ep.without(video=True)], query_pool=2)[0]
    assert no_video[bd.QUERY_LATENT].shape == (5, D) and not no_video[bd.QUERY_LATENT].any()


def test_query_pool_without_encoder_tokens_names_the_episode(h):
    ep = _episode(h=h)
    ep.source = "robot/PushToMark"
    with pytest.raises(ValueError, match=r"episode 0 \(robot/PushToMark\) has no encoder tokens"):
        _windows([ep], query_pool=2)
