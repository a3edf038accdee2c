"""Tests for wamlab.encoders.reconstruction: the (KL-)autoencoder standing in for FLOMO's video VAE."""

import dataclasses

import numpy as np
import pytest
import torch

from wamlab.encoders import reconstruction as R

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


def test_cpu_preset_shapes_64px_to_8x8x16():
    model = R.ConvAutoencoder(R.PRESETS["cpu"]).eval()
    x = _shapes(2, 64)
    with torch.no_grad():
        z = model.encode(x)
        assert z.shape == (2, 16, 8, 8) and model.latent_shape == (16, 8, 8)
        y = model.decode(z)
        assert y.shape == (2, 3, 64, 64) and y.min() >= 0 and y.max() <= 1
        # video: leading dims are kept; float [0, 1] input equals uint8 input
        zt = model.encode(x[None].expand(3, -1, -1, -1, -1))
        assert zt.shape == (3, 2, 16, 8, 8)
        torch.testing.assert_close(model.encode(x.float() / 255), z)
        assert model.decode(zt).shape == (3, 2, 3, 64, 64)
    with pytest.raises(ValueError):
        model.decode(torch.zeros(2, 16, 4, 4))


def test_paper_preset_geometry_is_f16_c16():
    cfg = R.PRESETS["paper"]
    assert cfg.image_size // 2 ** len(cfg.channel_mult) == 16 and cfg.latent_channels == 16


def test_kl_divergence_formula():
    assert R.kl_divergence(torch.zeros(4), torch.zeros(4)).item() == 0.0
    mu, lv = torch.tensor([1.0, -2.0]), torch.tensor([0.5, -1.0])
    expected = 0.5 * (mu**2 + lv.exp() - 1 - lv).mean()
    torch.testing.assert_close(R.kl_divergence(mu, lv), expected)


def test_encode_is_deterministic_mean_and_plain_ae_option():
    model = R.ConvAutoencoder(R.PRESETS["test"]).eval()
    x = _shapes(2, 32)
    with torch.no_grad():
        assert torch.equal(model.encode(x), model.encode(x))
        mu, logvar = model.moments(x.float() / 255)
        torch.testing.assert_close(model.encode(x), mu)  # identity normalisation before training
        assert logvar.shape == mu.shape
    plain = R.ConvAutoencoder(dataclasses.replace(R.PRESETS["test"], variational=False))
    assert plain.moments(x.float() / 255)[1] is None
    assert plain.encode(x).shape == (2, 4, 8, 8)


def _fit(objective, tensors, **settings):
    """Train ``objective`` on ``tensors`` through the one training loop (CPU, no bar)."""
    return objective.fit(tensors, progress=False, device="cpu", **settings)


def test_reconstruction_error_drops_below_0p025_after_a_short_fit():
    """A handful (8) of 32-px frames, 80 steps: pixel MSE (images in [0, 1]) from ~0.1 to < 0.025."""
    cfg = dataclasses.replace(R.PRESETS["test"], steps=80, batch_size=8)
    objective = R.AutoencoderObjective(cfg)
    images = _shapes(8, 32)
    before = objective.finalize({"images": images})["train_mse_images"]
    res = _fit(objective, {"images": images})
    assert res.step == cfg.steps and res.history[-1]["loss"] < res.history[0]["loss"]
    after = objective.finalize({"images": images})["train_mse_images"]
    assert after < 0.025 and after < before / 3, (before, after)
    # finalize normalised the latents: ~zero mean, unit std per channel over the data
    with torch.no_grad():
        z = objective.model.encode(images)
        assert z.mean(dim=(0, 2, 3)).abs().max() < 1e-3
        torch.testing.assert_close(
            z.std(dim=(0, 2, 3)), torch.ones(cfg.latent_channels), atol=1e-3, rtol=0
        )
        # decode undoes the normalisation: same image as decoding the raw mean latent
        mu, _ = objective.model.moments(images.float() / 255)
        raw = ((objective.model.decode_raw(mu) + 1) / 2).clamp(0, 1)
        torch.testing.assert_close(objective.model.decode(z), raw, atol=1e-5, rtol=0)


def test_flow_images_enter_every_batch_at_their_share():
    cfg = dataclasses.replace(R.PRESETS["test"], batch_size=8, flow_fraction=0.25)
    objective = R.AutoencoderObjective(cfg)
    images = torch.zeros(12, 3, 32, 32, dtype=torch.uint8)
    flow = torch.full((3, 3, 32, 32), 255, dtype=torch.uint8)
    dataset, sampler = objective.training_data({"images": images, "flow": flow})
    assert len(dataset) == 15
    for step in range(4):  # fewer flow images than two batches take: read across epochs
        batch = torch.stack([dataset[i]["images"] for i in sampler.batch_indices(step, cfg.batch_size)])
        assert batch.shape == (8, 3, 32, 32)
        assert int((batch.flatten(1).float().mean(1) == 255).sum()) == 2  # 25 % flow
    # without flow images: the loop's default shuffled epochs over the frames
    assert objective.training_data({"images": images})[1] is None
    assert _fit(objective, {"images": images, "flow": flow}, steps=2).step == 2
