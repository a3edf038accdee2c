"""Tests for wamlab.nn.vision: ConvEncoder and SpatialSoftmax."""

import pytest
import torch

from wamlab.nn.vision import ConvEncoder, SpatialSoftmax

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("pooling", ["spatial_softmax", "avg"])
def test_shapes_and_gradients(pooling):
    torch.manual_seed(0)
    enc = ConvEncoder(3, width=8, out_dim=24, image_size=32, pooling=pooling, num_keypoints=6)
    x = torch.rand(5, 3, 32, 32, requires_grad=True)
    y = enc(x)
    assert y.shape == (5, 24) and torch.isfinite(y).all()
    y.square().sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is not None for p in enc.parameters())
    assert enc.grid_size == 8 and enc.feature_dim == 16  # 32 -> 16 (stem) -> 8 (one stage of 2 * width)
    assert enc.feature_map(x).shape == (5, 16, 8, 8)
    assert enc.tokens(x).shape == (5, 64, 16)


def test_default_stages_reach_8x8():
    assert ConvEncoder(image_size=64).grid_size == 8
    assert ConvEncoder(image_size=256, width=4).grid_size == 8
    assert ConvEncoder(image_size=16).grid_size == 4  # at least one stage


def test_uint8_and_resize_match_float_input():
    torch.manual_seed(0)
    enc = ConvEncoder(3, width=8, out_dim=16, image_size=16).eval()
    img = torch.randint(0, 256, (2, 3, 16, 16), dtype=torch.uint8)
    assert torch.allclose(enc(img), enc(img.float() / 255.0), atol=1e-6)
    big = torch.rand(2, 3, 40, 40)
    assert enc(big).shape == (2, 16)  # resized to 16 px


def test_outputs_do_not_depend_on_the_batch():
    # GroupNorm, never BatchNorm: a sample's features are the same alone or in a batch
    torch.manual_seed(0)
    enc = ConvEncoder(3, width=8, out_dim=16, image_size=16)
    x = torch.rand(6, 3, 16, 16)
    assert torch.allclose(enc(x)[2:3], enc(x[2:3]), atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in enc.modules())


def test_spatial_softmax_finds_the_peak():
    ss = SpatialSoftmax(2, num_keypoints=None)
    fmap = torch.zeros(1, 2, 5, 9)
    fmap[0, 0, 0, 8] = 50.0  # top right: x = +1, y = -1
    fmap[0, 1, 2, 4] = 50.0  # centre
    kp = ss(fmap).view(2, 2)
    assert torch.allclose(kp[0], torch.tensor([1.0, -1.0]), atol=1e-4)
    assert torch.allclose(kp[1], torch.tensor([0.0, 0.0]), atol=1e-4)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="pooling"):
        ConvEncoder(pooling="max")
    with pytest.raises(ValueError, match="width"):
        ConvEncoder(width=0)
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        ConvEncoder(image_size=16)(torch.rand(2, 1, 16, 16))
