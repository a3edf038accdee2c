"""Tests for wamlab.encoders.geometry: the register ViT standing in for LaST's VGGT-Omega latents."""

import dataclasses

import pytest
import torch

from wamlab.encoders import geometry as G

pytestmark = pytest.mark.usefixtures("one_thread")


def _planes(n: int, size: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Tilted planes: depth = z0 + a u + b v (0.5..1.5 m + tilt); the image is a checkerboard
    whose red/blue shading encodes depth. Returns (uint8 [n, 3, s, s], depth [n, s, s])."""
    g = torch.Generator().manual_seed(seed)
    u = (torch.arange(size) + 0.5) / size - 0.5
    vv, uu = torch.meshgrid(u, u, indexing="ij")
    z0 = 0.5 + torch.rand(n, 1, 1, generator=g)
    a, b = (torch.rand(2, n, 1, 1, generator=g) - 0.5) * 0.8
    depth = z0 + a * uu + b * vv
    checker = ((torch.floor(uu * 8) + torch.floor(vv * 8)) % 2)[None].expand_as(depth)
    shade = (1.6 - depth).clamp(0, 1)
    img = torch.stack([shade, 0.3 + 0.4 * checker, 1 - shade], 1)
    return (img * 255).round().to(torch.uint8), depth


@pytest.mark.parametrize("registers", [1, 5, 16])
def test_register_count_is_honoured(registers):
    cfg = dataclasses.replace(G.PRESETS["test"], num_registers=registers)
    enc = G.GeometryEncoder(cfg).eval()
    x, _ = _planes(3, cfg.image_size, 0)
    z = enc(x)
    assert z.shape == (3, registers, cfg.embed_dim) and enc.num_registers == registers
    # several future frames per sample: [B, F, 3, H, W] -> [B, F, R, D]
    assert enc(x[None].expand(2, -1, -1, -1, -1)).shape == (2, 3, registers, cfg.embed_dim)


def test_cpu_preset_has_lasts_16_registers():
    assert G.PRESETS["cpu"].num_registers == 16 and G.PRESETS["paper"].num_registers == 16


def test_depth_is_decoded_from_the_registers_only():
    cfg = G.PRESETS["test"]
    enc = G.GeometryEncoder(cfg).eval()
    x, _ = _planes(2, cfg.image_size, 0)
    torch.nn.init.normal_(enc.depth_head.weight)  # make the decoder output depend on its input
    with torch.no_grad():
        z = enc(x)
        d = enc.predict_depth(x, source="registers")
        assert d.shape == (2, cfg.image_size, cfg.image_size)
        c = cfg
        torch.testing.assert_close(d, enc.decode_log_depth(z).exp().clamp(c.min_depth, c.max_depth))
        z2, patches = enc.encode_tokens(x.float() / 255)
        torch.testing.assert_close(z2, z)
        assert patches.shape == (2, enc.num_patches, cfg.embed_dim)
        assert enc.predict_depth(x).shape == d.shape  # dense head
        with pytest.raises(ValueError):
            enc.predict_depth(x, source="nope")


def test_point_map_back_projects_the_predicted_depth():
    cfg = G.PRESETS["test"]
    enc = G.GeometryEncoder(cfg).eval()
    x, _ = _planes(1, cfg.image_size, 0)
    K = torch.tensor([[20.0, 0.0, 16.0], [0.0, 20.0, 16.0], [0.0, 0.0, 1.0]])
    with torch.no_grad():
        pts = enc.point_map(x, K)
        d = enc.predict_depth(x)
    assert pts.shape == (1, cfg.image_size, cfg.image_size, 3)
    torch.testing.assert_close(pts[..., 2], d)
    i, j = 3, 25  # row, column: pixel centre (j + 0.5, i + 0.5)
    torch.testing.assert_close(pts[0, i, j, 0], (j + 0.5 - 16.0) / 20.0 * d[0, i, j])
    torch.testing.assert_close(pts[0, i, j, 1], (i + 0.5 - 16.0) / 20.0 * d[0, i, j])


def _fit(objective, tensors, **settings):
    """Train ``objective`` on ``tensors`` through the one training loop (CPU, no bar)."""
    return objective.fit(tensors, progress=False, device="cpu", **settings)


def test_depth_of_a_synthetic_plane_beats_the_mean_after_a_short_fit():
    cfg = dataclasses.replace(G.PRESETS["test"], steps=100, batch_size=16)
    objective = G.GeometryObjective(cfg)
    assert objective.no_weight_decay() == ["model.pos_embed", "model.queries", "model.registers"]
    planes = dict(zip(("images", "depth"), _planes(64, cfg.image_size, 0)))
    held = dict(zip(("images", "depth"), _planes(32, cfg.image_size, 1)))
    res = _fit(objective, planes)
    assert res.step == cfg.steps and res.history[-1]["loss"] < 0.2 * res.history[0]["loss"]
    m = objective.finalize(planes, held)
    # the baseline predicts the per-pixel median training depth for every held-out plane;
    # both the dense head and the depth decoded from the registers alone beat it
    for head in ("", "_registers"):
        assert m[f"eval_rmse_m{head}"] < 0.7 * m["eval_rmse_m_baseline"], m
        assert m[f"eval_log_l1{head}"] < 0.7 * m["eval_log_l1_baseline"], m
    # the dense head is far better than the baseline (about 0.15 of its error after 100 steps)
    assert m["eval_rmse_m"] < 0.3 * m["eval_rmse_m_baseline"], m
