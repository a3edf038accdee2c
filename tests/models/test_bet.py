"""Tests for the BeT baseline (wamlab.models.baselines.bet)."""

import pytest
import torch

import wamlab.models.baselines.bet  # noqa: F401  (registers "bet")
from wamlab import keys
from wamlab.models.baselines.bet import (
    BeTPolicy,
    decode_actions,
    encode_actions,
    fit_bins,
    focal_loss,
)
from wamlab.models.baselines.config import BeTConfig
from wamlab.policy import make_policy

H, A, S, IMG, K = 4, 3, 5, 16, 4


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = dict(chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG, vision_width=4,
               num_keypoints=4, vision_out_dim=8, dim=16, n_heads=2, n_layers=1, n_bins=K, window=2,
               device="cpu")
    cfg.update(kw)
    return make_policy("bet", **cfg)


def _batch(b=3, cams=("head",), t=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    batch = {keys.OBS_STATE: torch.randn(b, t, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool)}
    for c in cams:
        batch[keys.image_key(c)] = torch.rand(b, t, 3, IMG, IMG, generator=g)
    return batch


def _obs(batch):
    return {k: v for k, v in batch.items() if not k.startswith(keys.ACTION)}


def _clusters(seed=0):
    true = torch.tensor([[4.0, 4.0, 0.0], [-4.0, 4.0, 1.0], [4.0, -4.0, -1.0], [-4.0, -4.0, 2.0]])
    g = torch.Generator().manual_seed(seed)
    pts = true[:, None] + 0.05 * torch.randn(4, 60, 3, generator=g)
    return true, pts[:, torch.randperm(60, generator=g)].transpose(0, 1).reshape(-1, 3)


def test_kmeans_recovers_well_separated_centres_deterministically():
    true, pts = _clusters()
    centers = fit_bins(pts, 4, seed=3)
    dist = torch.cdist(true, centers)
    assert dist.min(dim=1).values.max() < 0.05 and set(dist.argmin(dim=1).tolist()) == {0, 1, 2, 3}
    assert torch.equal(fit_bins(pts, 4, seed=3), centers)
    assert torch.equal(fit_bins(pts.numpy(), 4, seed=3), centers)
    many = fit_bins(torch.zeros(10, 2), 3)  # fewer distinct points than bins: centres coincide
    assert torch.equal(many, torch.zeros(3, 2))
    with pytest.raises(ValueError, match="fewer than k"):
        fit_bins(pts[:3], 4)


def test_bin_plus_offset_reconstructs_training_actions():
    _, pts = _clusters()
    centers = fit_bins(pts, 4)
    bins, offsets = encode_actions(pts, centers)
    assert torch.allclose(decode_actions(bins, offsets, centers), pts, atol=1e-6)
    # through the policy: an oracle head whose logits pick the true bin and whose offset is the residual
    p = _policy(chunk_size=2, n_action_steps=1).eval()
    p.prepare(pts)
    actions = pts[:6].view(3, 2, A)
    b, r = encode_actions(actions, p.bin_centers)
    logits = torch.full((3, 2, K), -30.0).scatter(-1, b.unsqueeze(-1), 30.0)
    offs = torch.randn(3, 2, K, A).scatter(2, b[..., None, None].expand(-1, -1, 1, A), r.unsqueeze(2))
    p._head = lambda obs: (logits, offs)
    obs = _obs(_batch())
    assert torch.allclose(p.predict_action_chunk(obs, temperature=0.0), actions, atol=1e-6)
    assert torch.allclose(p.predict_action_chunk(obs, temperature=1.0), actions, atol=1e-6)


def test_forward_needs_bins_and_reports_named_losses():
    p = _policy()
    batch = _batch()
    with pytest.raises(RuntimeError, match="prepare"):
        p(batch)
    p.prepare(batch[keys.ACTION], is_pad=batch[keys.pad_key(keys.ACTION)])
    assert bool(p.bins_fitted) and "bin_centers" in p.state_dict()
    loss, metrics = p(batch)
    assert set(metrics) == {"loss", "bin", "offset", "bin_acc"} and torch.isfinite(loss)
    assert metrics["loss"] == pytest.approx(metrics["bin"] + 100.0 * metrics["offset"], rel=1e-5)
    loss.backward()
    assert all(q.grad is not None for q in p.parameters())
    chunk = p.eval().predict_action_chunk(_obs(batch), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, H, A)
    logits = torch.tensor([[2.0, 0.0, -1.0]])
    ce = torch.nn.functional.cross_entropy(logits, torch.tensor([0]))
    assert focal_loss(logits, torch.tensor([0]), 0.0) == pytest.approx(float(ce))
    assert focal_loss(logits, torch.tensor([0]), 2.0) < 0.1 * ce  # well-classified: down-weighted


def test_padded_actions_do_not_change_the_loss_and_history_window():
    p = _policy()
    batch = _batch(t=3)
    p.prepare(batch[keys.ACTION])
    batch[keys.pad_key(keys.ACTION)][:, -2:] = True
    loss = p(batch)[0]
    batch[keys.ACTION][:, -2:] = 100.0
    assert torch.equal(p(batch)[0], loss)
    older = dict(batch)
    older[keys.OBS_STATE] = batch[keys.OBS_STATE].clone()
    older[keys.OBS_STATE][:, 0] += 5.0  # outside the 2-frame window
    assert torch.equal(p(older)[0], loss)
    older[keys.OBS_STATE][:, 1] += 5.0  # inside it
    assert not torch.equal(p(older)[0], loss)


def test_prepare_from_a_dataset_with_a_normalizer():
    samples = [{keys.ACTION: torch.full((H, A), float(i % 4)), keys.pad_key(keys.ACTION): torch.tensor(
        [False, False, True, True])} for i in range(12)]
    samples[0][keys.ACTION][2:] = 99.0  # padded: must not become a bin

    class Halve:
        def normalize(self, batch):
            return {k: v / 2 for k, v in batch.items()}

    p = _policy()
    centers = p.prepare(samples, normalizer=Halve())
    assert sorted(centers[:, 0].tolist()) == [0.0, 0.5, 1.0, 1.5]


def test_overfits_a_fixed_batch():
    p = _policy(cameras=(), dim=32, n_layers=2, n_bins=8)
    batch = _batch(b=8, cams=())
    p.prepare(batch[keys.ACTION])
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    first = p(batch)[1]
    for _ in range(100):
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = p(batch)[1]
    assert last["loss"] < 0.2 * first["loss"] and last["bin_acc"] > 0.9


def test_presets_and_paper_parameter_count():
    paper = BeTConfig.from_preset("paper", action_dim=14, state_dim=20)
    assert (paper.window, paper.n_bins, paper.n_layers, paper.n_heads, paper.dim) == (10, 64, 6, 6, 120)
    assert (paper.chunk_size, paper.focal_gamma, paper.offset_loss_scale) == (1, 2.0, 1000.0)
    with torch.device("meta"):
        n = BeTPolicy(paper).num_parameters()
    print(f"BeT paper preset: {n / 1e6:.1f}M parameters")
    assert 5e6 < n < 20e6
    cpu = BeTConfig.from_preset("cpu", action_dim=14, state_dim=20, device="cpu")
    assert BeTPolicy(cpu).num_parameters() < 600_000
    with pytest.raises(ValueError, match="temperature"):
        BeTConfig(temperature=-1.0)


def test_train_calls_prepare_so_bet_needs_no_manual_bin_fitting(tmp_path):
    from wamlab.train import TrainConfig, train

    class Windows(torch.utils.data.Dataset):
        def __init__(self):
            full = _batch(b=12, seed=4)
            self.items = [{k: v[i] for k, v in full.items()} for i in range(12)]

        def __len__(self):
            return len(self.items)

        def __getitem__(self, i):
            return self.items[i]

    policy = _policy()
    res = train(policy, Windows(), TrainConfig(steps=3, batch_size=4, out_dir=str(tmp_path), save_every=3,
                                               progress=False, device="cpu", warmup_steps=0))
    assert res.step == 3
    assert bool(policy.bins_fitted) and torch.isfinite(policy.bin_centers).all()
