"""Tests for wamlab.encoders.semantic: the DINO-trained ViT (Being-M0.7's latent space)."""

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from wamlab.encoders import semantic as S

pytestmark = pytest.mark.usefixtures("one_thread")


def _shapes(n: int, size: int, seed: int = 0) -> torch.Tensor:
    """Synthetic frames: a coloured background with three coloured discs, uint8 [n, 3, s, s]."""
    g = np.random.default_rng(seed)
    out = np.zeros((n, size, size, 3), np.uint8)
    yy, xx = np.mgrid[:size, :size]
    for i in range(n):
        out[i] = g.integers(0, 255, 3)
        for _ in range(3):
            cx, cy = g.uniform(0, size, 2)
            r = g.uniform(size / 8, size / 3)
            out[i][(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = g.integers(0, 255, 3)
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


TEST = S.PRESETS["test"]


def test_encoder_tokens_shapes_and_input_conventions():
    enc = S.SemanticEncoder(TEST).eval()
    x = _shapes(3, TEST.image_size)
    tokens = enc(x)
    n = (TEST.image_size // TEST.patch_size) ** 2
    assert tokens.shape == (3, 1 + n, TEST.embed_dim) == (3, enc.num_tokens, enc.embed_dim)
    out = enc.encode(x)
    assert out["cls"].shape == (3, TEST.embed_dim) and out["patches"].shape == (
        3,
        n,
        TEST.embed_dim,
    )
    torch.testing.assert_close(out["cls"], tokens[:, 0])
    # uint8 and float [0, 1] inputs agree; extra leading dims are kept; other sizes are resized
    torch.testing.assert_close(enc(x.float() / 255.0), tokens)
    assert enc(x[None].expand(2, -1, -1, -1, -1)).shape == (2, 3, 1 + n, TEST.embed_dim)
    assert enc(torch.rand(2, 3, 48, 48)).shape == (2, 1 + n, TEST.embed_dim)
    # crops of another size get interpolated positional embeddings (local crops)
    small = enc.forward_normalized(torch.randn(2, 3, TEST.local_size, TEST.local_size))
    assert small.shape == (2, 1 + (TEST.local_size // TEST.patch_size) ** 2, TEST.embed_dim)


def test_multi_crop_shapes_range_and_reproducibility():
    x = _shapes(4, TEST.image_size).float() / 255.0
    a = S.multi_crop(x, TEST, torch.Generator().manual_seed(3))
    b = S.multi_crop(x, TEST, torch.Generator().manual_seed(3))
    assert len(a) == TEST.global_crops + TEST.local_crops
    for i, v in enumerate(a):
        size = TEST.image_size if i < TEST.global_crops else TEST.local_size
        assert v.shape == (4, 3, size, size)
        assert v.min() >= 0.0 and v.max() <= 1.0
        torch.testing.assert_close(v, b[i])
    assert not torch.equal(a[0], a[1])  # two global views differ


def test_random_resized_crop_full_scale_without_flip_is_identity():
    x = torch.rand(2, 3, 16, 16)
    y = S.random_resized_crop(
        x, 16, (1.0, 1.0), torch.Generator().manual_seed(0), ratio=(1.0, 1.0), flip_p=0.0
    )
    torch.testing.assert_close(y, x, atol=1e-5, rtol=0)
    flipped = S.random_resized_crop(
        x, 16, (1.0, 1.0), torch.Generator(), ratio=(1.0, 1.0), flip_p=1.0
    )
    torch.testing.assert_close(flipped, x.flip(-1), atol=1e-5, rtol=0)


def test_color_jitter_off_is_identity_and_grayscale_is_gray():
    x = torch.rand(3, 3, 8, 8)
    torch.testing.assert_close(
        S.color_jitter(x, torch.Generator(), p=0.0, grayscale_p=0.0), x, atol=1e-5, rtol=0
    )
    g = S.color_jitter(x, torch.Generator(), p=0.0, grayscale_p=1.0)
    assert torch.allclose(g[:, 0], g[:, 1]) and torch.allclose(g[:, 1], g[:, 2])


def test_dino_loss_matches_its_definition():
    torch.manual_seed(0)
    k, b, n_g, n_s = 7, 5, 2, 4
    loss_fn = S.DinoLoss(k, n_g, student_temp=0.1, center_momentum=0.9)
    loss_fn.center.copy_(torch.randn(1, k))
    s, t = torch.randn(n_s * b, k), torch.randn(n_g * b, k)
    expected, terms = 0.0, 0
    for i in range(n_g):
        q = F.softmax((t[i * b : (i + 1) * b] - loss_fn.center) / 0.04, dim=-1)
        for j in range(n_s):
            if j != i:
                lp = F.log_softmax(s[j * b : (j + 1) * b] / 0.1, dim=-1)
                expected += (-(q * lp).sum(-1)).mean()
                terms += 1
    torch.testing.assert_close(loss_fn(s, t, 0.04), expected / terms)


def test_center_update_is_exact_ema_of_batch_mean():
    loss_fn = S.DinoLoss(6, 2, center_momentum=0.9)
    c0 = torch.randn(1, 6)
    loss_fn.center.copy_(c0)
    t = torch.randn(10, 6)
    loss_fn.update_center(t)
    assert torch.equal(loss_fn.center, c0 * 0.9 + t.mean(0, keepdim=True) * (1 - 0.9))
    # the loss itself leaves the center alone
    before = loss_fn.center.clone()
    loss_fn(torch.randn(20, 6), t, 0.04)
    assert torch.equal(loss_fn.center, before)


def test_ema_momentum_schedule():
    assert S.ema_momentum(0, 100, 0.996, 1.0) == pytest.approx(0.996)
    assert S.ema_momentum(99, 100, 0.996, 1.0) == pytest.approx(1.0)
    mid = S.ema_momentum(50, 101, 0.996, 1.0)
    assert mid == pytest.approx(0.998)


def _fit(objective, tensors, **settings):
    """Train ``objective`` on ``tensors`` through the one training loop (CPU, no bar)."""
    return objective.fit(tensors, progress=False, device="cpu", **settings)


def test_after_step_moves_the_teacher_to_the_student_and_the_center_to_the_teacher():
    cfg = dataclasses.replace(TEST, steps=10)
    objective = S.DinoObjective(cfg)
    images = _shapes(8, cfg.image_size)
    # the teacher starts as a copy of the student and gets no gradients
    for pt, ps in zip(objective.teacher.parameters(), objective.student.parameters()):
        assert torch.equal(pt, ps) and not pt.requires_grad
    torch.manual_seed(0)
    objective.train()
    for step in (1, 2, 3):
        loss, metrics = objective({"images": images})
        loss.backward()
        with torch.no_grad():  # a plain gradient step of the student
            for p in objective.student.parameters():
                p.sub_(0.01 * p.grad)
                p.grad = None
        t0 = [p.clone() for p in objective.teacher.parameters()]
        c0 = objective.loss_fn.center.clone()
        objective.after_step(step)
        m = S.ema_momentum(step - 1, cfg.steps, cfg.ema_momentum, cfg.ema_momentum_end)
        assert metrics["teacher_momentum"] == m and int(objective.steps_done) == step
        moved = 0
        for p_t, old, p_s in zip(objective.teacher.parameters(), t0, objective.student.parameters()):
            assert torch.equal(p_t, old * m + p_s * (1 - m))
            moved += int(not torch.equal(p_t, p_s))
        assert moved > 0
        assert not torch.equal(objective.loss_fn.center, c0)


def test_the_loop_freezes_the_last_layer_for_the_first_steps_and_counts_steps_across_a_resume(tmp_path):
    cfg = dataclasses.replace(TEST, steps=4, freeze_last_layer_steps=2, warmup_frac=0.5)
    objective = S.DinoObjective(cfg)
    last0 = objective.student.head.last.detach().clone()
    assert objective.train_config().warmup_steps == 2
    # no weight decay on the positional embeddings (nor on biases, norms)
    assert objective.no_weight_decay() == ["student.backbone.pos_embed"]
    images = {"images": _shapes(8, cfg.image_size)}
    part = _fit(objective, images, out_dir=str(tmp_path), max_steps_per_run=2)
    assert part.step == 2 and int(objective.steps_done) == 2
    assert torch.equal(objective.student.head.last, last0)  # frozen for the first two steps
    assert {"loss", "teacher_momentum", "teacher_temp", "teacher_entropy", "lr"} <= set(part.metrics)
    _fit(objective, images, out_dir=str(tmp_path))
    assert int(objective.steps_done) == 4 and not torch.equal(objective.student.head.last, last0)


def test_dino_loss_decreases_on_a_tiny_corpus():
    cfg = dataclasses.replace(TEST, steps=30, batch_size=8)
    objective = S.DinoObjective(cfg)
    images = _shapes(16, cfg.image_size)
    torch.manual_seed(0)
    objective.init_center(images)  # start from a settled center (see DinoObjective.init_center)
    res = _fit(objective, {"images": images}, log_every=1)
    losses = [row["loss"] for row in res.history]
    assert len(losses) == cfg.steps and np.isfinite(losses).all()
    assert np.mean(losses[-10:]) < np.mean(losses[:3]) - 0.5, losses
    assert objective.finalize({"images": images})["feature_std"] > 0.01  # the teacher did not collapse
