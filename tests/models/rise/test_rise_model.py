"""RISE policy: mixture, sampling convention, objectives and phases, runtime."""

import math

import numpy as np
import pytest
import torch

from wamlab import keys
from wamlab.models.rise.config import RISEConfig
from wamlab.models.rise.model import RISEPolicy, rise_euler_reference
from wamlab.nn.flow import flow_loss
from wamlab.policy import make_policy, policy_class


def tiny(**kw):
    torch.manual_seed(0)
    return make_policy("rise", None, preset="test", device="cpu", **kw)


def batch(b=3, cfg=None, seed=0):
    cfg = cfg or RISEConfig.from_preset("test")
    g = torch.Generator().manual_seed(seed)
    out = {keys.OBS_STATE: torch.randn(b, 1, cfg.state_dim, generator=g),
           keys.image_key("head"): torch.rand(b, 1, 3, cfg.image_size, cfg.image_size, generator=g),
           keys.TASK: ["walk to the table", "pick up the apple", "put the apple in the sink"][:b] * (b // 3 + 1),
           keys.ACTION: torch.randn(b, cfg.chunk_size, cfg.action_dim, generator=g),
           keys.pad_key(keys.ACTION): torch.zeros(b, cfg.chunk_size, dtype=torch.bool)}
    out[keys.TASK] = out[keys.TASK][:b]
    out[keys.pad_key(keys.ACTION)][0, -1] = True
    return out


def test_registered_and_presets():
    assert policy_class("rise") is RISEPolicy
    paper = RISEConfig.from_preset("paper")
    assert (paper.n_experts, paper.num_inference_steps, paper.chunk_size, paper.n_expert_layers, paper.dim) == (
        2, 4, 16, 16, 1536)
    assert (paper.time_alpha, paper.time_beta, paper.time_s) == (1.5, 1.0, 0.999)
    cpu = RISEConfig.from_preset("cpu")
    assert cpu.action_dim == 16 and cpu.upper_dims == (0, 13) and cpu.lower_dims == (13, 16)


@pytest.mark.parametrize("field,value", [("beta", 0.0), ("transition_delta", 0.5), ("transition_delta", 1.0),
                                         ("upper_dims", (0, 20)), ("training_mode", "bogus"),
                                         ("locomotion_expert", 2), ("vision", "vit")])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        RISEConfig.from_preset("test", **{field: value})
    with pytest.raises(ValueError, match="training_mode"):
        RISEConfig.from_preset("test", n_experts=3, training_mode="rise")


def test_gate_on_simplex_and_mixture_is_the_gated_sum_of_experts():
    p = tiny()
    b = batch()
    for e in p.experts:  # non-zero outputs (the DiT output layer starts at zero)
        torch.nn.init.normal_(e.out.weight, std=0.3)
    torch.nn.init.normal_(p.meta.net[-1].weight, std=1.0)
    with torch.no_grad():
        ctx, logits = p.encode(b)
        g = torch.softmax(logits, -1)
        assert torch.allclose(p.gate(b), g) and torch.allclose(g.sum(-1), torch.ones(3))
        x = torch.randn(3, 4, 16)
        tau = torch.full((3,), 0.4)
        v = [e(x, tau, **ctx) for e in p.experts]
        want = g[:, :1, None] * v[0] + g[:, 1:, None] * v[1]
        assert torch.allclose(p.mixed_velocity(x, tau, ctx, g), want.squeeze(1) if want.ndim == 4 else want,
                              atol=1e-6)


def test_sampling_equals_eq12_in_rises_own_time_convention():
    p = tiny()
    for e in p.experts:
        torch.nn.init.normal_(e.out.weight, std=0.3)
    torch.nn.init.normal_(p.meta.net[-1].weight, std=1.0)
    p.eval()
    b = batch()
    noise = torch.randn(3, 4, 16, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        ours = p.predict_action_chunk(b, noise=noise)
        ctx, logits = p.encode(b)
        ref = rise_euler_reference(p.pi0_velocities(ctx), torch.softmax(logits, -1), noise, 4)
    assert torch.allclose(ours, ref, atol=1e-5)
    assert torch.allclose(p.last_gate, torch.softmax(logits, -1))
    assert ours.shape == (3, 4, 16)


def test_single_expert_objective_is_plain_flow_matching():
    p = tiny(n_experts=1, training_mode="no_warmup")
    b = batch()
    torch.manual_seed(3)
    loss, metrics = p(b)
    torch.manual_seed(3)
    ctx, _ = p.encode(b)
    pad = b[keys.pad_key(keys.ACTION)]
    from wamlab.models.common import fill_padded_actions

    x_tau, tau, _, u = p.flow.noisy(fill_padded_actions(b[keys.ACTION], pad))
    want = flow_loss(p.experts[0](x_tau, tau, **ctx), u, ~pad, reduction="per_sample").mean()
    assert math.isclose(float(loss.detach()), float(want.detach()), rel_tol=1e-6)
    assert metrics["loss_meta"] == 0.0 and metrics["resp_0"] == 1.0


def test_phases_follow_the_training_mode_and_the_step_buffer():
    b = batch()
    p = tiny()  # warmup_steps = 2
    with pytest.raises(RuntimeError, match="prepare"):
        p(b)
    p.fit_energy_stats(torch.randn(50, 16))
    warm = [p(b)[1]["warm"] for _ in range(4)]
    assert warm == [1.0, 1.0, 0.0, 0.0] and int(p.train_step) == 4
    assert "train_step" in p.state_dict()
    q = tiny(training_mode="energy_only")
    q.fit_energy_stats(torch.randn(50, 16))
    assert [q(b)[1]["warm"] for _ in range(4)] == [1.0] * 4
    r = tiny(training_mode="no_warmup")
    assert [r(b)[1]["warm"] for _ in range(2)] == [0.0, 0.0]  # no energy stats needed
    p.eval()
    p(b)
    assert int(p.train_step) == 4  # evaluation forwards do not advance the schedule


def test_main_objective_sends_no_expert_gradient_to_the_expert_without_responsibility():
    p = tiny(training_mode="no_warmup", beta=1e-4)
    with torch.no_grad():
        p.experts[1].out.bias.fill_(5.0)  # expert 1 is far worse on every sample -> r = [1, 0]
    loss, m = p(batch())
    assert m["resp_0"] == 1.0
    loss.backward()
    g1 = [q.grad for q in p.experts[1].parameters() if q.grad is not None]
    assert all(float(g.abs().max()) == 0.0 for g in g1)
    assert float(p.experts[0].out.weight.grad.abs().max()) > 0


def test_energy_statistics_fit():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(200, 16, generator=g, dtype=torch.float64).float()
    rest = torch.full((16,), -1.0)
    q = tiny(energy_upper_center="mean")
    st = q.fit_energy_stats(a, rest=rest)  # frames = chunks of one step
    assert torch.allclose(st.mu_upper, a[:, :13].mean(0), atol=1e-6)
    assert torch.allclose(st.mu_lower, torch.full((3,), -1.0))
    assert math.isclose(float(st.sigma_lower), float((a[:, 13:] + 1).norm(dim=-1).square().mean().sqrt()),
                        rel_tol=1e-5)
    assert math.isclose(float(st.sigma_upper), float((a[:, :13] - a[:, :13].mean(0)).norm(dim=-1).square()
                                                     .mean().sqrt()), rel_tol=1e-5)
    q = tiny(energy_lower_center="mean", energy_upper_center="mean")
    assert torch.allclose(q.fit_energy_stats(a).mu_lower, a[:, 13:].mean(0), atol=1e-6)
    # default: the upper-body centre is each chunk's first action (arm motion within the chunk)
    p = tiny()
    chunks = torch.randn(30, 4, 16, generator=g)
    valid = torch.ones(30, 4, dtype=torch.bool)
    valid[:, -1] = False
    st = p.fit_energy_stats(chunks, valid)
    dev = (chunks[:, :3, :13] - chunks[:, :1, :13]).norm(dim=-1)
    assert math.isclose(float(st.sigma_upper), float(dev.square().mean().sqrt()), rel_tol=1e-5)
    still = chunks.clone()
    still[:, :, :13] = 7.0  # a static arm pose, far from any mean: no upper-body activity
    from wamlab.models.rise.losses import energy_pseudo_responsibility

    r = energy_pseudo_responsibility(still, valid, st, 2.0, p.upper, p.lower)
    assert float(r[:, 1].max()) < 0.5  # only the lower body can look active


def test_prepare_reads_datasets_of_samples_and_episodes():
    p = tiny(energy_upper_center="mean")
    data = [{keys.ACTION: torch.full((4, 16), float(i))} for i in range(5)]
    st = p.prepare(data)
    assert torch.allclose(st.mu_upper, torch.full((13,), 2.0))
    assert bool(p.energy_ready)

    class Episodes:  # the WindowDataset interface prepare reads (episodes cut at their end)
        class dataset:
            @staticmethod
            def episode(e, ks):
                return {keys.ACTION: np.arange(3 * 16, dtype=np.float32).reshape(3, 16) + 100 * e}

        episodes = [0, 1]
        action_key = keys.ACTION

    q = tiny()
    q.prepare(Episodes())
    # chunks of 4 from 3-frame episodes: frame 0 sees 3 valid steps, frame 2 one
    steps = torch.arange(3.0)
    dev = torch.cat([(steps[t:] - t) * 16 ** 0 for t in range(3)])  # each dim moves by 16 per step
    want = float(((dev * 16) ** 2 * 13).mean().sqrt())
    assert math.isclose(float(q.energy_sigma[1]), want, rel_tol=1e-5)


def test_runtime_advances_on_scripted_gates_and_never_shows_the_long_instruction(monkeypatch):
    from wamlab.models.rise import transitions as T

    p = tiny()
    p.eval()
    # manipulation gate: loco-confident, then ambiguous at step 3 -> advance to subtask 2
    script = iter([0.1, 0.1, 0.1, 0.5, 0.5, 0.9, 0.9, 0.5] + [0.5] * 50)
    resets = []
    monkeypatch.setattr(p, "gate", lambda obs: torch.tensor([[1 - (g := next(script)), g]]))
    orig_reset = p.reset
    monkeypatch.setattr(p, "reset", lambda: (resets.append(1), orig_reset()))
    tr = T.run_subtask_sequence(p, "MovePick", seed=0, transitions="gating", max_steps=10, image_size=32,
                                window=1)
    assert tr.detections == [3]  # the second entry at step 7 finds no later subtask to advance to
    assert tr.triggers == [3, 7]
    assert tr.instruction_index == [0, 0, 0, 1, 1, 1, 1, 1, 1, 1]
    assert len(resets) == 2  # episode start + one advance (the queue is flushed)
    assert tr.instructions[0] == "walk to the table" and tr.instructions[1].startswith("pick up the ")
    assert tr.long_instruction not in tr.instructions
    assert tr.steps == 10 and len(tr.gate) == 10
    assert np.allclose(tr.gbar[:3], 0.1)
    oracle = T.run_subtask_sequence(tiny(n_experts=1, training_mode="no_warmup").eval(), "MovePick", seed=0,
                                    transitions="oracle", max_steps=4, image_size=32)
    assert oracle.instruction_index == [0] * 4 and oracle.detections == []
    with pytest.raises(ValueError, match="two-expert"):
        T.run_subtask_sequence(tiny(n_experts=1, training_mode="no_warmup"), "MovePick", seed=0)
