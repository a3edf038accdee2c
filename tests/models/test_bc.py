"""Tests for the BC baseline (wamlab.models.baselines)."""

import pytest
import torch

from wamlab import keys
from wamlab.models.baselines import BCConfig, BCPolicy
from wamlab.models.common import masked_regression_loss
from wamlab.policy import make_config, make_policy

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = dict(chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG, vision_width=4,
               vision_out_dim=8, num_keypoints=4, state_hidden=8, hidden_dim=16, device="cpu")
    cfg.update(kw)
    return make_policy("bc", **cfg)


def _batch(b=3, cams=("head",), time_axis=False):
    g = torch.Generator().manual_seed(1)
    batch = {keys.OBS_STATE: torch.randn(b, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool), keys.TASK: ["pick the apple"] * b}
    for c in cams:
        batch[keys.image_key(c)] = torch.rand(b, 3, IMG, IMG, generator=g)
    if time_axis:  # WindowDataset's context axis K = 1
        for k in [keys.OBS_STATE] + [keys.image_key(c) for c in cams]:
            batch[k] = batch[k].unsqueeze(1)
    return batch


def test_forward_reports_named_losses_and_backprops():
    p = _policy()
    loss, metrics = p(_batch())
    assert set(metrics) == {"loss", "l1", "mse"} and metrics["loss"] == metrics["l1"]
    loss.backward()
    assert all(q.grad is not None for q in p.parameters())
    loss, metrics = _policy(loss="mse")(_batch())
    assert metrics["loss"] == pytest.approx(metrics["mse"])


def test_padded_positions_do_not_count():
    p = _policy()
    batch = _batch()
    batch[keys.pad_key(keys.ACTION)][:, -2:] = True
    loss, _ = p(batch)
    batch[keys.ACTION][:, -2:] += 100.0  # garbage past the episode end
    assert torch.equal(p(batch)[0], loss)
    pred = torch.zeros(1, 2, 1)
    assert masked_regression_loss(pred, torch.ones(1, 2, 1), torch.ones(1, 2, dtype=torch.bool), "l1") == 0


def test_predict_and_select_action_and_time_axis():
    p = _policy(cameras=("head", "wrist_left")).eval()
    obs = {k: v for k, v in _batch(cams=("head", "wrist_left")).items() if k != keys.ACTION}
    chunk = p.predict_action_chunk(obs)
    assert chunk.shape == (3, H, A)
    obs_k = {k: v for k, v in _batch(cams=("head", "wrist_left"), time_axis=True).items() if k != keys.ACTION}
    assert torch.allclose(p.predict_action_chunk(obs_k), chunk)
    a0, a1 = p.select_action(obs), p.select_action(obs)
    assert torch.allclose(a0, chunk[:, 0]) and torch.allclose(a1, chunk[:, 1])


def test_errors_name_the_key():
    p = _policy(cameras=("head", "wrist_left"))
    with pytest.raises(KeyError, match="observation.images.wrist_left"):
        p(_batch())
    batch = _batch(cams=("head", "wrist_left"))
    batch[keys.OBS_STATE] = torch.randn(3, S + 1)
    with pytest.raises(ValueError, match="observation.state"):
        p(batch)
    batch = _batch(cams=("head", "wrist_left"))
    batch[keys.ACTION] = torch.randn(3, H + 1, A)
    with pytest.raises(ValueError, match="action"):
        p(batch)


def test_instruction_conditioning_with_the_hashing_encoder():
    p = _policy(text_encoder="hashing").eval()
    assert keys.TASK in p.input_keys()
    obs = {k: v for k, v in _batch().items() if k != keys.ACTION}
    a = p.predict_action_chunk(obs)
    b = p.predict_action_chunk({**obs, keys.TASK: ["close the cabinet door"] * 3})
    assert not torch.allclose(a, b)
    assert torch.equal(p.predict_action_chunk({**obs, keys.TASK: "pick the apple"}), a)  # one string = all rows
    assert not any(k.startswith("_text") for k in p.state_dict())  # the frozen encoder is not saved


def test_presets():
    cpu = BCPolicy(make_config("bc", "cpu", action_dim=14, state_dim=20, device="cpu"))
    assert cpu.num_parameters() < 400_000
    assert cpu.config.image_size == 64 and cpu.config.cameras == ("head",)
    paper = make_config("bc", "paper", action_dim=14, state_dim=20)
    assert paper.cameras == ("head", "wrist_left", "wrist_right") and paper.image_size == 256
    assert paper.chunk_size == 16 and paper.n_action_steps == 16
    n = BCPolicy(paper.replace(text_encoder="hashing", device="cpu")).num_parameters()  # same 384-d text input
    assert 18e6 < n < 22e6  # FLOMO's "20M behavior-cloning (BC) baseline"
    for bad, field in [({"loss": "huber"}, "loss"), ({"pooling": "max"}, "pooling"),
                       ({"hidden_dim": 0}, "hidden_dim"), ({"dropout": 1.5}, "dropout")]:
        with pytest.raises(ValueError, match=field):
            BCConfig(**bad)


def test_overfits_a_fixed_batch():
    p = _policy(hidden_dim=64)
    batch = _batch(b=4)
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    first = p(batch)[1]["loss"]
    for _ in range(150):
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert p(batch)[1]["loss"] < 0.2 * first
