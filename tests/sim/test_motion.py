"""Tests for the unified head-root motion representation (Being-M0.7 §3.2, App. A.3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wamlab.sim.embodiment import Keypoints
from wamlab.sim.motion import (
    MotionSpec,
    decode_head_position,
    decode_local_ee,
    decode_motion,
    encode_motion,
    head_position_torch,
    local_ee_torch,
    local_vel_loss,
    stack_keypoints,
    traj_loss,
)


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _trajectory(T: int = 24, seed: int = 0) -> Keypoints:
    """A walking, turning, nodding body with moving hands and feet (world frame)."""
    rng = np.random.default_rng(seed)
    yaw = 0.7 + np.cumsum(rng.normal(0, 0.15, T))
    pitch = 0.3 * np.sin(np.linspace(0, 3, T))
    roll = 0.1 * np.cos(np.linspace(0, 2, T))
    head_rot = np.stack(
        [_rot("z", y) @ _rot("y", p) @ _rot("x", r) for y, p, r in zip(yaw, pitch, roll)]
    )
    head_pos = np.cumsum(rng.normal(0, 0.05, (T, 3)), axis=0) + np.array([1.5, -2.0, 1.6])
    head_pos[:, 2] = 1.6 + 0.03 * np.sin(np.arange(T))
    hands = head_pos[:, None] + rng.normal(0, 0.3, (T, 2, 3)) - np.array([0, 0, 0.4])
    feet = head_pos[:, None] + rng.normal(0, 0.1, (T, 2, 3))
    feet[..., 2] = 0.05 * rng.random((T, 2))
    return Keypoints(head_pos=head_pos, head_rot=head_rot, hands=hands, feet=feet)


def _transform(kp: Keypoints, yaw: float, shift: np.ndarray) -> Keypoints:
    Rz = _rot("z", yaw)
    f = lambda x: x @ Rz.T + shift  # noqa: E731
    return Keypoints(
        head_pos=f(kp.head_pos), head_rot=Rz @ kp.head_rot, hands=f(kp.hands), feet=f(kp.feet)
    )


def test_layout_is_22d_partition():
    assert MotionSpec.DIM == 22 and len(MotionSpec.NAMES) == 22
    cover = np.zeros(22, int)
    for sl in (MotionSpec.HEAD_POS, MotionSpec.HEAD_ROT, MotionSpec.LOCAL_EE):
        cover[sl] += 1
    assert np.all(cover == 1)
    cover[:] = 0
    for sl in (
        MotionSpec.PLANAR_VEL,
        MotionSpec.HEIGHT,
        MotionSpec.YAW_RATE,
        MotionSpec.ROT6D,
        MotionSpec.LEFT_HAND,
        MotionSpec.RIGHT_HAND,
        MotionSpec.LEFT_FOOT,
        MotionSpec.RIGHT_FOOT,
    ):
        cover[sl] += 1
    assert np.all(cover == 1)
    assert MotionSpec.LOCAL_EE.stop - MotionSpec.LOCAL_EE.start == MotionSpec.D_LOCAL == 12


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5, np.pi])
def test_invariant_to_heading_and_floor_translation(yaw):
    kp = _trajectory()
    m = encode_motion(kp)
    m2 = encode_motion(_transform(kp, yaw, np.array([3.0, -7.0, 0.0])))
    np.testing.assert_allclose(m2, m, atol=1e-9)


def test_round_trip_exact():
    kp = _trajectory(seed=3)
    m, frame = encode_motion(kp, return_frame=True)
    assert m.shape == (24, 22)
    back = decode_motion(m, frame)
    for name in ("head_pos", "head_rot", "hands", "feet"):
        np.testing.assert_allclose(getattr(back, name), getattr(kp, name), atol=1e-6)
    np.testing.assert_allclose(encode_motion(decode_motion(m)), m, atol=1e-6)
    # canonical frame: origin at the head's initial ground projection, initial heading removed
    canon = decode_motion(m)
    np.testing.assert_allclose(canon.head_pos[0], [0.0, 0.0, kp.head_pos[0, 2]], atol=1e-9)
    assert abs(canon.head_rot[0, 1, 0]) < 1e-9 and canon.head_rot[0, 0, 0] > 0


def test_round_trip_head_looking_straight_down():
    kp = _trajectory(T=6, seed=1)
    kp.head_rot[2] = _rot("z", 0.4) @ _rot("y", np.pi / 2)  # forward axis = -z (degenerate heading)
    m, frame = encode_motion(kp, return_frame=True)
    assert np.all(np.isfinite(m))
    np.testing.assert_allclose(decode_motion(m, frame).head_rot, kp.head_rot, atol=1e-6)


def test_accepts_sequences_and_arrays():
    kp = _trajectory(T=5)
    frames = [Keypoints(kp.head_pos[t], kp.head_rot[t], kp.hands[t], kp.feet[t]) for t in range(5)]
    m = encode_motion(kp)
    np.testing.assert_allclose(encode_motion(frames), m)
    np.testing.assert_allclose(encode_motion(stack_keypoints(frames)), m)
    np.testing.assert_allclose(
        encode_motion(head_pos=kp.head_pos, head_rot=kp.head_rot, hands=kp.hands, feet=kp.feet), m
    )
    with pytest.raises(ValueError, match="hands"):
        encode_motion(
            head_pos=kp.head_pos, head_rot=kp.head_rot, hands=kp.hands[:, :1], feet=kp.feet
        )


def test_standing_still_is_constant():
    kp = _trajectory(T=1)
    T = 10
    still = Keypoints(
        *(np.repeat(getattr(kp, n), T, axis=0) for n in ("head_pos", "head_rot", "hands", "feet"))
    )
    m = encode_motion(still)
    np.testing.assert_allclose(m, np.broadcast_to(m[0], m.shape), atol=1e-12)
    np.testing.assert_allclose(m[:, MotionSpec.PLANAR_VEL], 0.0, atol=1e-12)
    np.testing.assert_allclose(m[:, MotionSpec.YAW_RATE], 0.0, atol=1e-12)
    np.testing.assert_allclose(m[:, MotionSpec.HEIGHT], np.full((T, 1), kp.head_pos[0, 2]))


def test_walking_forward_and_turning_semantics():
    T, v, w = 8, 0.1, 0.2
    yaw = 0.5 + w * np.arange(T)
    pos = np.zeros((T, 3))
    pos[:, 2] = 1.5
    for t in range(1, T):
        pos[t, :2] = pos[t - 1, :2] + v * np.array([np.cos(yaw[t - 1]), np.sin(yaw[t - 1])])
    rot = np.stack([_rot("z", y) for y in yaw])
    hands = pos[:, None] + np.einsum(
        "tij,ej->tei", rot, np.array([[0.3, 0.2, -0.4], [0.3, -0.2, -0.4]])
    )
    feet = pos[:, None] + np.einsum(
        "tij,ej->tei", rot, np.array([[0.0, 0.1, -1.5], [0.0, -0.1, -1.5]])
    )
    m = encode_motion(head_pos=pos, head_rot=rot, hands=hands, feet=feet)
    np.testing.assert_allclose(
        m[1:, MotionSpec.PLANAR_VEL], np.tile([v, 0.0], (T - 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(m[1:, MotionSpec.YAW_RATE], w, atol=1e-12)
    np.testing.assert_allclose(
        m[:, MotionSpec.LEFT_HAND], np.tile([0.3, 0.2, -0.4], (T, 1)), atol=1e-12
    )
    np.testing.assert_allclose(
        m[:, MotionSpec.RIGHT_FOOT], np.tile([0.0, -0.1, -1.5], (T, 1)), atol=1e-12
    )
    np.testing.assert_allclose(
        m[:, MotionSpec.ROT6D], np.tile([1, 0, 0, 0, 1, 0], (T, 1)), atol=1e-12
    )


def test_different_heights_same_hand_terms():
    kp = _trajectory(T=12, seed=5)
    tall = Keypoints(kp.head_pos.copy(), kp.head_rot, kp.hands.copy(), kp.feet.copy())
    short = Keypoints(kp.head_pos.copy(), kp.head_rot, kp.hands.copy(), kp.feet.copy())
    short.head_pos[:, 2] -= 0.45  # a shorter body ...
    short.hands[..., 2] -= 0.45  # ... with its hands at the same places relative to the head
    m_tall, m_short = encode_motion(tall), encode_motion(short)
    np.testing.assert_allclose(m_short[:, MotionSpec.HANDS], m_tall[:, MotionSpec.HANDS], atol=1e-9)
    np.testing.assert_allclose(
        m_short[:, MotionSpec.HEIGHT], m_tall[:, MotionSpec.HEIGHT] - 0.45, atol=1e-9
    )
    assert not np.allclose(m_short[:, MotionSpec.FEET], m_tall[:, MotionSpec.FEET])


def test_torch_decoders_match_numpy():
    m = np.stack([encode_motion(_trajectory(seed=s)) for s in range(3)])  # [B, T, 22]
    mt = torch.tensor(m, dtype=torch.float64)
    np.testing.assert_allclose(head_position_torch(mt).numpy(), decode_head_position(m), atol=1e-12)
    np.testing.assert_allclose(local_ee_torch(mt).numpy(), decode_local_ee(m), atol=0)
    assert decode_local_ee(m).shape == (3, 24, 4, 3)


def _slow_traj(m_hat, m, mask):
    g_hat, g = decode_head_position(m_hat), decode_head_position(m)
    total, n = 0.0, 0
    for b in range(m.shape[0]):
        for t in range(m.shape[1]):
            if mask[b, t]:
                total += float(np.sqrt(np.sum((g_hat[b, t] - g[b, t]) ** 2)))
                n += 1
    return total / n


def _slow_local_vel(m_hat, m, mask):
    l_hat, l = (
        decode_local_ee(m_hat).reshape(*m.shape[:2], 12),
        decode_local_ee(m).reshape(*m.shape[:2], 12),
    )
    total, n = 0.0, 0
    for b in range(m.shape[0]):
        for t in range(1, m.shape[1]):
            if mask[b, t] and mask[b, t - 1]:
                d = (l_hat[b, t] - l_hat[b, t - 1]) - (l[b, t] - l[b, t - 1])
                total += float(np.sum(d**2))
                n += 1
    return total / (n * 12)


def test_losses_zero_for_equal_inputs_and_match_reference():
    rng = np.random.default_rng(0)
    m = np.stack([encode_motion(_trajectory(seed=s)) for s in range(4)])
    m_hat = m + rng.normal(0, 0.05, m.shape)
    mask = rng.random(m.shape[:2]) > 0.3
    mt, mht, maskt = (torch.tensor(a) for a in (m, m_hat, mask))
    assert float(traj_loss(mt, mt)) == 0.0 and float(local_vel_loss(mt, mt)) == 0.0
    assert float(traj_loss(mt, mt, maskt)) == 0.0 and float(local_vel_loss(mt, mt, maskt)) == 0.0
    np.testing.assert_allclose(
        float(traj_loss(mht, mt, maskt)), _slow_traj(m_hat, m, mask), rtol=1e-10
    )
    np.testing.assert_allclose(
        float(local_vel_loss(mht, mt, maskt)), _slow_local_vel(m_hat, m, mask), rtol=1e-10
    )
    full = np.ones(m.shape[:2], bool)
    np.testing.assert_allclose(float(traj_loss(mht, mt)), _slow_traj(m_hat, m, full), rtol=1e-10)
    np.testing.assert_allclose(
        float(local_vel_loss(mht, mt)), _slow_local_vel(m_hat, m, full), rtol=1e-10
    )


def test_losses_differentiable_and_empty_mask():
    m = torch.tensor(
        np.stack([encode_motion(_trajectory(seed=s)) for s in range(2)]), dtype=torch.float32
    )
    m_hat = (m + 0.01 * torch.randn_like(m)).requires_grad_(True)
    (traj_loss(m_hat, m) + local_vel_loss(m_hat, m)).backward()
    assert torch.isfinite(m_hat.grad).all() and m_hat.grad.abs().sum() > 0
    g_eq = m.clone().requires_grad_(True)
    traj_loss(g_eq, m).backward()  # zero error: the norm's gradient must stay finite
    assert torch.isfinite(g_eq.grad).all()
    empty = torch.zeros(m.shape[:2], dtype=torch.bool)
    assert traj_loss(m_hat, m, empty).detach().item() == 0.0
    assert local_vel_loss(m_hat, m, empty).detach().item() == 0.0
    with pytest.raises(ValueError, match="mask"):
        traj_loss(m_hat, m, empty[:, :3])
    with pytest.raises(ValueError, match="m_hat"):
        local_vel_loss(m_hat[..., :5], m)
