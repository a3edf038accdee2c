"""Tests for the GR00T-style flow-matching DiT head (wamlab.models.baselines.flow_dit)."""

import pytest
import torch

import wamlab.models.baselines.flow_dit  # noqa: F401  (registers "flow_dit")
from wamlab import keys
from wamlab.models.baselines.config import FlowDiTConfig
from wamlab.models.baselines.flow_dit import FlowDiTPolicy
from wamlab.models.common import fill_padded_actions, obs_history
from wamlab.models.dit import FlowActionHead
from wamlab.policy import make_policy

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = dict(chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG, vision_width=4,
               dim=16, n_heads=2, n_layers=2, device="cpu")
    cfg.update(kw)
    return make_policy("flow_dit", **cfg)


def _batch(b=3, cams=("head",), seed=1, tasks=None):
    g = torch.Generator().manual_seed(seed)
    batch = {keys.OBS_STATE: torch.randn(b, S, generator=g), keys.ACTION: torch.randn(b, H, A, generator=g),
             keys.pad_key(keys.ACTION): torch.zeros(b, H, dtype=torch.bool),
             keys.TASK: tasks or ["pick the apple"] * b}
    for c in cams:
        batch[keys.image_key(c)] = torch.rand(b, 3, IMG, IMG, generator=g)
    return batch


def _obs(batch):
    return {k: v for k, v in batch.items() if not k.startswith(keys.ACTION)}


def _randomise_output(p):
    """The velocity read-out is zero-initialised (DiT); give it weights so inputs show."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for m in p.modules():
            if isinstance(m, torch.nn.Linear) and not m.weight.abs().sum():
                m.weight.copy_(0.3 * torch.randn(m.weight.shape, generator=g))


def test_forward_metrics_time_sampler_and_steps():
    p = _policy()
    loss, metrics = p(_batch())
    assert set(metrics) == {"loss", "flow"} and torch.isfinite(loss)
    loss.backward()
    assert all(q.grad is not None for q in p.parameters())
    assert p.flow.num_steps == 4 and (p.flow.schedule, p.flow.alpha, p.flow.beta) == ("beta", 1.5, 1.0)
    tau = p.flow.sample_time(20000, generator=torch.Generator().manual_seed(0))
    assert tau.min() >= 1 - 0.999 and tau.max() <= 1  # Beta(1.5, 1): noisy end emphasised, mean 0.6
    assert tau.mean() == pytest.approx(0.001 + 0.999 * 0.6, abs=0.01)
    assert p.eval().predict_action_chunk(_obs(_batch())).shape == (3, H, A)
    bad = _batch()
    bad[keys.ACTION] = torch.randn(3, H + 1, A)
    with pytest.raises(ValueError, match="action"):
        p(bad)


@pytest.mark.parametrize("conditioning", ["cross", "prefix"])
def test_exact_velocity_oracle_recovers_the_target(conditioning):
    p = _policy(conditioning=conditioning).eval()
    batch = _batch()
    x0 = batch[keys.ACTION]
    p.velocity = lambda x, tau, ctx: (x - x0) / tau.view(-1, 1, 1)  # exact straight-path velocity
    assert torch.allclose(p.predict_action_chunk(_obs(batch)), x0, atol=1e-5)  # K = 4 Euler steps
    loss, _ = p(batch)  # the training regression target is the same eps - x0
    assert loss < 1e-4


def test_padded_actions_do_not_change_the_loss():
    p = _policy()
    batch = _batch()
    batch[keys.pad_key(keys.ACTION)][:, 1:] = True
    torch.manual_seed(0)
    loss = p(batch)[0]
    batch[keys.ACTION][:, 1:] = 50.0
    torch.manual_seed(0)
    assert torch.equal(p(batch)[0], loss)
    a = torch.arange(6.0).view(1, 6, 1)
    pad = torch.tensor([[True, False, True, True, False, True]])
    assert fill_padded_actions(a, pad).flatten().tolist() == [1, 1, 1, 1, 4, 4]


def test_instruction_tokens_condition_and_are_masked_per_row():
    p = _policy(text_encoder="hashing", n_context_layers=1).eval()
    _randomise_output(p)
    assert keys.TASK in p.input_keys()
    tasks = ["pick up the red apple from the table", "go"]
    obs = _obs(_batch(b=2, tasks=tasks))
    noise = torch.randn(2, H, A, generator=torch.Generator().manual_seed(3))
    both = p.predict_action_chunk(obs, noise=noise)
    for i in range(2):  # a short instruction padded in a batch equals it alone
        row = {k: (v[i:i + 1] if torch.is_tensor(v) else [v[i]]) for k, v in obs.items()}
        assert torch.allclose(p.predict_action_chunk(row, noise=noise[i:i + 1]), both[i:i + 1], atol=1e-5)
    other = p.predict_action_chunk({**obs, keys.TASK: ["close the cabinet", "go"]}, noise=noise)
    assert not torch.allclose(other[0], both[0]) and torch.allclose(other[1], both[1], atol=1e-6)
    assert not any(k.startswith("tokenizer._text") for k in p.state_dict())


def test_flow_action_head_is_a_reusable_expert():
    heads = torch.nn.ModuleList(FlowActionHead(A, H, 16, 2, 2, context_dim=8, cross_every=2,
                                               n_future_tokens=3) for _ in range(3))
    x, tau = torch.randn(2, H, A), torch.rand(2)
    ctx = {"context": torch.randn(2, 5, 8), "context_mask": torch.tensor([[1, 1, 1, 0, 0], [1] * 5]).bool(),
           "prefix": torch.randn(2, 1, 16)}
    assert all(torch.equal(h(x, tau, **ctx), torch.zeros(2, H, A)) for h in heads)  # adaLN-Zero + zero read-out
    assert [b.cross_attn is not None for b in heads[0].blocks] == [True, False]  # GR00T interleaving
    g = torch.softmax(torch.randn(2, 3), -1)  # a RISE-style mixture of experts' velocities
    _randomise_output(heads)
    mix = sum(g[:, i].view(-1, 1, 1) * h(x, tau, **ctx) for i, h in enumerate(heads))
    assert mix.shape == (2, H, A) and torch.isfinite(mix).all()
    with pytest.raises(ValueError, match="context"):
        heads[0](x, tau)


def test_overfits_a_fixed_batch():
    p = _policy(cameras=(), dim=32, n_layers=2, time_schedule="uniform")
    batch = _batch(b=4, cams=())
    opt = torch.optim.AdamW(p.parameters(), lr=1e-2)

    def eval_loss():
        torch.manual_seed(123)
        return sum(p(batch)[1]["loss"] for _ in range(4)) / 4

    first = eval_loss()
    for _ in range(100):
        loss, _ = p(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert eval_loss() < 0.8 * first  # adaLN-Zero gates start closed: slower than the U-Net


def test_history_helper_and_paper_preset():
    x = torch.arange(6.0).view(1, 3, 2)
    assert obs_history(x, 1, 2).tolist() == [[[2, 3], [4, 5]]]
    assert obs_history(x, 1, 5).shape == (1, 5, 2) and obs_history(x, 1, 5)[0, 0].tolist() == [0, 1]
    assert obs_history(x, 1, 5, pad=False).shape == (1, 3, 2)
    assert obs_history(x[:, 0], 1, 1).shape == (1, 1, 2)
    paper = FlowDiTConfig.from_preset("paper", action_dim=14, state_dim=20)
    assert (paper.n_layers, paper.dim, paper.n_heads, paper.num_inference_steps) == (16, 1536, 32, 4)
    assert (paper.time_schedule, paper.time_alpha, paper.time_beta) == ("beta", 1.5, 1.0)
    with torch.device("meta"):  # MiniLM is never loaded: the text encoder is lazy
        p = FlowDiTPolicy(paper)
    n, n_head = p.num_parameters(), sum(q.numel() for q in p.head.parameters())
    print(f"flow_dit paper preset: {n / 1e6:.0f}M parameters ({n_head / 1e6:.0f}M in the DiT head)")
    assert 0.7e9 < n < 1.3e9 and len(p.head.blocks) == 16
    cpu = FlowDiTConfig.from_preset("cpu", action_dim=14, state_dim=20, device="cpu")
    assert FlowDiTPolicy(cpu).num_parameters() < 800_000
    with pytest.raises(ValueError, match="conditioning"):
        FlowDiTConfig(conditioning="concat")
