"""MIMO policy (wamlab.models.mimo.model): CVAE objective, z = 0 inference, ensembling, variants."""

import pytest
import torch

from wamlab import keys
from wamlab.models.mimo import MIMOConfig, MIMOPolicy
from wamlab.models.mimo.mrf import MRFBlock
from wamlab.policy import make_policy, offline_temporal_ensemble
from wamlab.train import TrainConfig, load_policy, train

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    return make_policy("mimo", preset="test", **kw)


def _batch(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {keys.OBS_STATE: torch.randn(b, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
            keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool),
            keys.image_key("head"): torch.rand(b, 3, IMG, IMG, generator=g)}


def _obs(batch):
    return {k: v for k, v in batch.items() if not k.startswith(keys.ACTION)}


def test_registered_and_presets_validate():
    p = _policy()
    assert isinstance(p, MIMOPolicy) and p.name == "mimo"
    cpu = MIMOConfig.from_preset("cpu")
    assert (cpu.state_dim, cpu.action_dim, cpu.temporal_ensemble_m, cpu.n_action_steps) == (35, 16, 0.01, 1)
    assert (cpu.alpha, cpu.window, cpu.kl_weight) == (0.4, 6, 10.0)
    with pytest.raises(ValueError, match="state_split"):
        MIMOConfig.from_preset("cpu", state_dim=8)
    with pytest.raises(ValueError, match="encoder"):
        MIMOConfig.from_preset("test", encoder="lstm")
    with pytest.raises(ValueError, match="n_heads"):
        MIMOConfig.from_preset("test", n_heads=3)


def test_forward_is_l1_plus_weighted_kl_and_every_parameter_learns():
    p = _policy()
    loss, m = p(_batch())
    assert set(m) == {"loss", "l1", "kl"}
    assert m["loss"] == pytest.approx(m["l1"] + 10.0 * m["kl"], rel=1e-5)
    assert 0.0 <= m["kl"] < 1e-2  # q(z | s, a) starts at the prior
    loss.backward()
    missing = [n for n, q in p.named_parameters() if q.grad is None]
    assert not missing, missing


def test_tokens_follow_the_papers_order():
    p = _policy()
    z = torch.zeros(3, 4)
    tok = p.tokens(_obs(_batch()), z)
    grid = p.grid
    assert tok.shape == (3, grid * grid + 3 + 1, 20)  # camera grid, X_q, X_g, X_b, X_z
    tok2 = p.tokens(_obs(_batch()), torch.ones(3, 4))
    assert torch.equal(tok[:, :-1], tok2[:, :-1]) and not torch.equal(tok[:, -1], tok2[:, -1])


def test_inference_uses_z_zero_and_is_deterministic():
    p = _policy().eval()
    obs = _obs(_batch())
    torch.manual_seed(1)
    a = p.predict_action_chunk(obs)
    torch.manual_seed(2)
    assert torch.equal(a, p.predict_action_chunk(obs)) and a.shape == (3, H, A)
    assert torch.equal(a, p.decode(obs, torch.zeros(3, 4)))
    assert not torch.allclose(a, p.decode(obs, torch.ones(3, 4)))


def test_padded_actions_do_not_change_the_loss():
    p = _policy()
    batch = _batch()
    batch[keys.pad_key(keys.ACTION)][:, -2:] = True
    torch.manual_seed(0)
    loss = p(batch)[0]
    batch[keys.ACTION][:, -2:] += 100.0
    torch.manual_seed(0)
    assert torch.allclose(p(batch)[0], loss, atol=1e-6)


def test_select_action_is_temporal_ensembling_of_the_chunks():
    p = _policy().eval()
    p.reset()
    chunks, acts = [], []
    for t in range(7):
        obs = _obs(_batch(b=1, seed=10 + t))
        chunks.append(p.predict_action_chunk(obs))
        acts.append(p.select_action(obs))
    ref = offline_temporal_ensemble(chunks, 0.01)
    assert torch.allclose(torch.stack(acts), ref, atol=1e-6)
    assert not torch.allclose(acts[-1], chunks[-1][:, 0])  # it is an average, not the newest chunk


@pytest.mark.parametrize("encoder,decoder", [("ecm", "act"), ("softmax", "mrf"), ("fastformer", "mrf"),
                                             ("swiftformer", "act")])
def test_variants_build_and_train(encoder, decoder):
    p = _policy(encoder=encoder, decoder=decoder)
    loss, m = p(_batch())
    loss.backward()
    assert torch.isfinite(loss) and p.predict_action_chunk(_obs(_batch())).shape == (3, H, A)
    assert isinstance(p.mrf_blocks[0], MRFBlock) == (decoder == "mrf")
    assert p.encoder.kind == encoder


def test_alpha_and_window_change_the_decoder_not_its_size():
    sizes = {_policy(alpha=a, window=k).num_parameters() for a in (0.0, 0.4, 1.0) for k in (1, 2, 4)}
    assert len(sizes) == 2  # only the fusion gate (both paths present) adds parameters


class _Synthetic(torch.utils.data.Dataset):
    def __init__(self, n=24):
        g = torch.Generator().manual_seed(0)
        self.s = torch.randn(n, S, generator=g)
        self.img = torch.rand(n, 3, IMG, IMG, generator=g)
        w = torch.randn(S, H * A, generator=g)
        self.a = (self.s @ w).view(n, H, A).tanh()

    def __len__(self):
        return len(self.s)

    def __getitem__(self, i):
        return {keys.OBS_STATE: self.s[i], keys.image_key("head"): self.img[i], keys.ACTION: self.a[i],
                keys.pad_key(keys.ACTION): torch.zeros(H, dtype=torch.bool)}


def test_trains_with_wamlab_train_and_reloads(tmp_path):
    p = _policy()
    res = train(p, _Synthetic(), TrainConfig(steps=60, batch_size=8, lr=5e-3, log_every=10, progress=False,
                                              out_dir=str(tmp_path), device="cpu"))
    first, last = res.history[0]["l1"], res.history[-1]["l1"]
    assert last < 0.8 * first
    q = load_policy(res.checkpoint, device="cpu")[0]
    obs = _obs(_batch())
    p.eval()
    assert torch.equal(q.predict_action_chunk(obs), p.predict_action_chunk(obs))


@pytest.mark.parametrize("decoder", ["mrf", "act"])
def test_instruction_token_conditions_the_chunk(decoder):
    p = _policy(text_encoder="hashing", decoder=decoder).eval()
    assert keys.TASK in p.input_keys() and keys.TASK not in _policy().input_keys()
    tasks = ["put the apple in the bowl", "put the cup in the bowl"]
    obs = {**_obs(_batch(b=2)), keys.TASK: tasks}
    z = torch.zeros(2, p.config.latent_dim)
    n_plain = _policy(decoder=decoder).tokens(_obs(_batch(b=2)), z).shape[1]
    assert p.tokens(obs, z).shape[1] == n_plain + 1  # X_l, before X_z
    both = p.predict_action_chunk(obs)
    swapped = p.predict_action_chunk({**obs, keys.TASK: tasks[::-1]})
    assert not torch.allclose(both, swapped)
    row = {k: (v[:1] if torch.is_tensor(v) else v[:1]) for k, v in obs.items()}
    assert torch.allclose(p.predict_action_chunk(row), both[:1], atol=1e-5)
    p.train()
    loss, _ = p({**_batch(b=2), keys.TASK: tasks})
    loss.backward()
    assert p.text_proj.weight.grad.abs().sum() > 0
    assert not any(k.startswith("_text") for k in p.state_dict())
