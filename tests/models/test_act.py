"""Tests for the ACT baseline (wamlab.models.baselines.act)."""

import pytest
import torch

import wamlab.models.baselines.act  # noqa: F401  (registers "act")
from wamlab import keys
from wamlab.models.baselines.act import ACTPolicy
from wamlab.models.baselines.config import ACTConfig
from wamlab.models.common import gaussian_kl
from wamlab.policy import make_policy, offline_temporal_ensemble

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = dict(chunk_size=H, n_action_steps=2, temporal_ensemble_m=None, action_dim=A, state_dim=S,
               image_size=IMG, vision_width=4, dim=16, n_heads=2, ffn_dim=32, n_encoder_layers=1,
               n_decoder_layers=1, n_vae_encoder_layers=1, latent_dim=4, device="cpu")
    cfg.update(kw)
    return make_policy("act", **cfg)


def _batch(b=3, cams=("head",), seed=1):
    g = torch.Generator().manual_seed(seed)
    batch = {keys.OBS_STATE: torch.randn(b, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool)}
    for c in cams:
        batch[keys.image_key(c)] = torch.rand(b, 3, IMG, IMG, generator=g)
    return batch


def _obs(batch):
    return {k: v for k, v in batch.items() if not k.startswith(keys.ACTION)}


def test_forward_reports_l1_and_kl_and_kl_starts_near_zero():
    p = _policy()
    loss, metrics = p(_batch())
    assert set(metrics) == {"loss", "l1", "kl"} and torch.isfinite(loss)
    assert metrics["loss"] == pytest.approx(metrics["l1"] + 10.0 * metrics["kl"], rel=1e-5)
    assert 0.0 <= metrics["kl"] < 1e-2  # q(z | s, a) starts at the prior
    loss.backward()
    assert all(q.grad is not None for q in p.parameters())
    mu, logvar = torch.zeros(2, 4), torch.zeros(2, 4)
    assert gaussian_kl(mu, logvar) == 0 and gaussian_kl(mu + 1, logvar) == pytest.approx(2.0)  # 0.5 * 4 dims


def test_inference_is_deterministic_with_z_zero():
    p = _policy().eval()
    obs = _obs(_batch())
    torch.manual_seed(1)
    a = p.predict_action_chunk(obs)
    torch.manual_seed(2)
    b = p.predict_action_chunk(obs)
    assert a.shape == (3, H, A) and torch.equal(a, b)
    assert torch.equal(a, p.decode(obs, torch.zeros(3, 4)))
    assert not torch.allclose(a, p.decode(obs, torch.ones(3, 4)))  # z matters to the decoder


def test_padded_actions_do_not_change_the_loss():
    p = _policy()
    batch = _batch()
    batch[keys.pad_key(keys.ACTION)][:, -2:] = True
    torch.manual_seed(0)
    loss = p(batch)[0]
    batch[keys.ACTION][:, -2:] += 100.0
    torch.manual_seed(0)
    assert torch.allclose(p(batch)[0], loss, rtol=0, atol=1e-6)  # masked out of the CVAE encoder and L1
    batch[keys.ACTION][:, 0] += 1.0
    torch.manual_seed(0)
    assert not torch.allclose(p(batch)[0], loss)


def test_temporal_ensembling_matches_the_offline_formula():
    p = _policy(n_action_steps=1, temporal_ensemble_m=0.5).eval()
    g = torch.Generator().manual_seed(3)
    obs_seq = [{**_obs(_batch(b=2)), keys.OBS_STATE: torch.randn(2, S, generator=g)} for _ in range(6)]
    chunks = [p.predict_action_chunk(o) for o in obs_seq]
    p.reset()
    online = torch.stack([p.select_action(o) for o in obs_seq])
    assert torch.allclose(online, offline_temporal_ensemble(chunks, 0.5), atol=1e-6)


def test_overfits_a_fixed_batch():
    p = _policy(cameras=(), dim=32, ffn_dim=64, kl_weight=1.0)
    batch = _batch(b=4, cams=())
    opt = torch.optim.AdamW(p.parameters(), lr=3e-3)
    first = p(batch)[1]["l1"]
    for _ in range(60):
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert p.eval().predict_action_chunk(_obs(batch)).shape == (4, H, A)
    assert p.train()(batch)[1]["l1"] < 0.6 * first


def test_presets_and_paper_parameter_count():
    cpu = ACTConfig.from_preset("cpu", action_dim=14, state_dim=20, device="cpu")
    assert cpu.temporal_ensemble_m == 0.01 and cpu.n_action_steps == 1
    assert ACTPolicy(cpu).num_parameters() < 600_000
    paper = ACTConfig.from_preset("paper", action_dim=14, state_dim=20)
    assert (paper.chunk_size, paper.n_encoder_layers, paper.n_decoder_layers, paper.dim) == (100, 4, 7, 512)
    assert (paper.ffn_dim, paper.n_heads, paper.latent_dim, paper.kl_weight) == (3200, 8, 32, 10.0)
    with torch.device("meta"):
        n = ACTPolicy(paper).num_parameters()
    print(f"ACT paper preset: {n / 1e6:.1f}M parameters")
    assert 70e6 < n < 100e6  # ACT reports ~80M with ResNet18s
    for bad, field in [({"dim": 30, "n_heads": 4}, "dim"), ({"dropout": 1.0}, "dropout"),
                       ({"n_decoder_layers": 0}, "n_decoder_layers")]:
        with pytest.raises(ValueError, match=field):
            ACTConfig(**bad)


def test_instruction_conditions_the_chunk_and_padded_text_tokens_are_masked():
    p = _policy(text_encoder="hashing").eval()
    assert keys.TASK in p.input_keys() and keys.TASK not in _policy().input_keys()
    obs = {**_obs(_batch(b=2)), keys.TASK: ["pick up the apple and put it in the bowl", "pick up the cup"]}
    both = p.predict_action_chunk(obs)
    for i in range(2):  # a short instruction padded in a batch equals it alone
        row = {k: (v[i:i + 1] if torch.is_tensor(v) else [v[i]]) for k, v in obs.items()}
        assert torch.allclose(p.predict_action_chunk(row), both[i:i + 1], atol=1e-5)
    other = p.predict_action_chunk({**obs, keys.TASK: ["close the cabinet door", "pick up the cup"]})
    assert not torch.allclose(other[0], both[0]) and torch.allclose(other[1], both[1], atol=1e-6)
    p.train()
    loss, _ = p({**_batch(b=2), keys.TASK: obs[keys.TASK]})
    loss.backward()
    assert p.tokenizer.text_proj[1].weight.grad.abs().sum() > 0
    assert not any(k.startswith("tokenizer._text") for k in p.state_dict())
    with pytest.raises(ValueError, match="text_encoder"):
        ACTConfig(text_encoder="bert")
