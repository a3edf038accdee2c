"""Tests for the flow-matching Diffusion Policy baseline (wamlab.models.baselines.diffusion)."""

import pytest
import torch

import wamlab.models.baselines.diffusion  # noqa: F401  (registers "diffusion")
from wamlab import keys
from wamlab.models.baselines.config import DiffusionConfig
from wamlab.models.baselines.diffusion import ConditionalUnet1D, DiffusionPolicy
from wamlab.policy import make_policy

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = dict(chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG, vision_width=4,
               num_keypoints=4, vision_out_dim=8, down_dims=(16, 32), n_groups=4, time_embed_dim=16,
               device="cpu")
    cfg.update(kw)
    return make_policy("diffusion", **cfg)


def _batch(b=3, cams=("head",), k=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    batch = {keys.OBS_STATE: torch.randn(b, k, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool)}
    for c in cams:
        batch[keys.image_key(c)] = torch.rand(b, k, 3, IMG, IMG, generator=g)
    return batch


def _obs(batch):
    return {k: v for k, v in batch.items() if not k.startswith(keys.ACTION)}


def _oracle(x0):
    """The exact velocity of the linear path towards the one target x0: (x_tau - x0) / tau."""
    return lambda x, tau, cond: (x - x0) / tau.view(-1, 1, 1)


def test_forward_reports_the_flow_loss_and_backprops():
    p = _policy()
    loss, metrics = p(_batch())
    assert set(metrics) == {"loss", "flow"} and torch.isfinite(loss) and metrics["loss"] > 0
    loss.backward()
    assert all(q.grad is not None for q in p.parameters())
    assert p.predict_action_chunk(_obs(_batch())).shape == (3, H, A)


def test_exact_velocity_oracle_recovers_the_target():
    p = _policy().eval()
    batch = _batch()
    x0 = batch[keys.ACTION]
    p.velocity = _oracle(x0)  # sampling integrates tau = 1 -> 0 with wamlab.nn.flow.euler_sample
    assert torch.allclose(p.predict_action_chunk(_obs(batch)), x0, atol=1e-5)
    p.flow.num_steps = 1  # even one Euler step lands on x0 for a straight path
    assert torch.allclose(p.predict_action_chunk(_obs(batch)), x0, atol=1e-5)
    loss, _ = p(batch)  # and the training target is that same velocity, eps - x0
    assert loss < 1e-3


def test_padded_actions_do_not_change_the_loss():
    p = _policy()
    batch = _batch()
    batch[keys.pad_key(keys.ACTION)][:, -2:] = True
    torch.manual_seed(0)
    loss = p(batch)[0]
    batch[keys.ACTION][:, -2:] = 100.0 * torch.randn(3, 2, A)
    torch.manual_seed(0)
    assert torch.equal(p(batch)[0], loss)  # neither in the network input nor in the loss
    batch[keys.ACTION][:, 0] += 1.0
    torch.manual_seed(0)
    assert not torch.equal(p(batch)[0], loss)


def test_observation_history_uses_the_last_n_obs_steps():
    p = _policy().eval()
    batch = _batch(k=3)
    noise = torch.randn(3, H, A, generator=torch.Generator().manual_seed(5))
    a = p.predict_action_chunk(_obs(batch), noise=noise)
    older = _obs(batch)
    older[keys.OBS_STATE] = older[keys.OBS_STATE].clone()
    older[keys.OBS_STATE][:, 0] += 10.0  # frame t-2 is outside n_obs_steps = 2
    assert torch.equal(p.predict_action_chunk(older, noise=noise), a)
    one = {k: v[:, -1] for k, v in _obs(batch).items()}  # no time axis: the frame is repeated
    rep = {k: v[:, -1:].expand(-1, 2, *v.shape[2:]) for k, v in _obs(batch).items()}
    assert torch.allclose(p.predict_action_chunk(one, noise=noise), p.predict_action_chunk(rep, noise=noise))


def test_overfits_a_fixed_batch():
    p = _policy(cameras=())
    batch = _batch(b=4, cams=())
    opt = torch.optim.AdamW(p.parameters(), lr=2e-3)

    def eval_loss():
        torch.manual_seed(123)
        return sum(p(batch)[1]["loss"] for _ in range(4)) / 4

    first = eval_loss()
    for _ in range(40):
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert eval_loss() < 0.8 * first


def test_unet_validation_and_paper_parameter_count():
    net = ConditionalUnet1D(3, 7, (8, 16, 32), kernel_size=3, n_groups=4, time_embed_dim=8)
    out = net(torch.randn(2, 8, 3), torch.rand(2), torch.randn(2, 7))
    assert out.shape == (2, 8, 3)
    with pytest.raises(ValueError, match="chunk_size"):
        DiffusionConfig(chunk_size=6, n_action_steps=2, down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="kernel_size"):
        DiffusionConfig(kernel_size=4)
    with pytest.raises(ValueError, match="n_groups"):
        DiffusionConfig(down_dims=(12, 24))
    paper = DiffusionConfig.from_preset("paper", action_dim=14, state_dim=20)
    assert paper.down_dims == (512, 1024, 2048) and paper.n_obs_steps == 2 and paper.kernel_size == 5
    assert (paper.chunk_size, paper.n_action_steps) == (16, 8)
    with torch.device("meta"):
        n = DiffusionPolicy(paper).num_parameters()
    print(f"Diffusion Policy paper preset: {n / 1e6:.1f}M parameters")
    assert 200e6 < n < 320e6  # Chi et al.'s CNN U-Net is ~255M
    cpu = DiffusionConfig.from_preset("cpu", action_dim=14, state_dim=20, device="cpu")
    assert DiffusionPolicy(cpu).num_parameters() < 2_000_000
