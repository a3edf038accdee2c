"""FLOMO joint denoiser: loss masking, variants, ID probe, attention, sampling, registry."""

import pytest
import torch

from wamlab import keys
from wamlab.models.flomo.config import (
    FUTURE_FLOW_LATENT,
    FUTURE_VIDEO_LATENT,
    MASK_FLOW,
    FlomoConfig,
    obs_latent_key,
)
from wamlab.models.flomo.model import GROUPS, FlomoPolicy
from wamlab.nn.flow import time_grid
from wamlab.policy import make_policy

B = 4


pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(**kw):
    torch.manual_seed(0)
    cfg = FlomoConfig.from_preset("test", device="cpu", **kw)
    p = FlomoPolicy(cfg)
    # break the zero-initialised output layers so that gradients flow everywhere
    for lin in (p.net.latent_out, p.net.action_out):
        torch.nn.init.normal_(lin.weight, std=0.1)
    for blk in p.net.blocks:
        torch.nn.init.normal_(blk.adaLN.linear.weight, std=0.05)
    return p


def _batch(c: FlomoConfig, b=B, seed=0):
    g = torch.Generator().manual_seed(seed)
    f, ch, s = len(c.flow_frames), c.latent_channels, c.latent_size
    out = {FUTURE_FLOW_LATENT: torch.randn(b, f, ch, s, s, generator=g),
           FUTURE_VIDEO_LATENT: torch.randn(b, f, ch, s, s, generator=g),
           keys.ACTION: torch.randn(b, c.chunk_size, c.action_dim, generator=g),
           keys.pad_key(keys.ACTION): torch.zeros(b, c.chunk_size, dtype=torch.bool),
           keys.TASK: ["put the apple in the bowl"] * b, keys.EMBODIMENT: ["robot"] * b,
           keys.MASK_ACTION: torch.ones(b, dtype=torch.bool)}
    for cam in c.cameras:
        out[obs_latent_key(cam)] = torch.randn(b, ch, s, s, generator=g)
    return out


def _grads(p, batch):
    p.zero_grad()
    loss, _, _ = p.losses(batch, generator=torch.Generator().manual_seed(7))
    loss.backward()
    return loss, {n: (q.grad.clone() if q.grad is not None else torch.zeros_like(q)) for n, q in p.named_parameters()}


def test_absent_action_gives_zero_loss_and_zero_gradient():
    p = _policy(variant="flomo")
    batch = _batch(p.config)
    batch[keys.MASK_ACTION] = torch.zeros(B, dtype=torch.bool)  # human video: flow only
    loss, grads = _grads(p, batch)
    _, errors, weights = p.losses(batch, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(loss, p.config.lambda_flow * errors["flow"].mean())
    assert torch.all(weights["action"] == 0)
    # the action read-out gets exactly no gradient, the flow read-out does
    assert torch.count_nonzero(grads["net.action_out.weight"]) == 0
    assert torch.count_nonzero(grads["net.action_out.bias"]) == 0
    assert torch.count_nonzero(grads["net.latent_out.weight"]) > 0


def test_absent_flow_gives_zero_gradient_to_the_flow_head():
    p = _policy(variant="flomo")
    batch = _batch(p.config)
    batch[MASK_FLOW] = torch.zeros(B, dtype=torch.bool)
    loss, grads = _grads(p, batch)
    _, errors, _ = p.losses(batch, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(loss, p.config.lambda_action * errors["action"].mean())
    assert torch.count_nonzero(grads["net.latent_out.weight"]) == 0
    assert torch.count_nonzero(grads["net.action_out.weight"]) > 0


def test_per_sample_masking_zeroes_that_samples_action_gradient():
    p = _policy(variant="flomo_video")
    batch = _batch(p.config)
    batch[keys.MASK_ACTION] = torch.tensor([False, True, True, False])
    captured = {}
    forward = p.net.forward

    def spy(*a, **k):
        out = forward(*a, **k)
        for v in out.values():
            v.retain_grad()
        captured.update(out)
        return out

    p.net.forward = spy
    loss, errors, weights = p.losses(batch, generator=torch.Generator().manual_seed(3))
    loss.backward()
    ga = captured["action"].grad
    assert torch.all(ga[[0, 3]] == 0) and torch.all(ga[[1, 2]].abs().sum((1, 2)) > 0)
    assert torch.all(captured["flow"].grad.abs().sum((1, 2, 3, 4)) > 0)
    # Eq. 4: sum over modalities of lambda * mask * per-sample error, averaged over the batch
    c = p.config
    expect = (c.lambda_flow * errors["flow"] + c.lambda_video * errors["video"]
              + c.lambda_action * batch[keys.MASK_ACTION].float() * errors["action"]).mean()
    torch.testing.assert_close(loss, expect)


def test_padded_action_steps_do_not_reach_the_loss():
    p = _policy()
    batch = _batch(p.config)
    batch[keys.pad_key(keys.ACTION)][:, 10:] = True
    l1, e1, _ = p.losses(batch, generator=torch.Generator().manual_seed(5))
    batch[keys.ACTION][:, 10:] += 100.0
    l2, e2, _ = p.losses(batch, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(e1["action"], e2["action"])


@pytest.mark.parametrize("variant,groups", [("flomo", ["image", "flow", "action"]),
                                            ("flomo_video", ["image", "flow", "video", "action"]),
                                            ("joint_video_action", ["image", "video", "action"])])
def test_variants_layout_and_outputs(variant, groups):
    p = _policy(variant=variant)
    c = p.config
    assert [g for g, _ in p.net.layout()] == groups
    n = p.net.token_groups()
    assert n.numel() == sum(k for _, k in p.net.layout())
    assert int((n == GROUPS.index("action")).sum()) == c.chunk_size
    loss, metrics = p(_batch(c))
    assert set(metrics) == {"loss", "action", *[g for g in groups if g in ("flow", "video")]}
    assert torch.isfinite(loss)


def test_id_probe_conditions_on_clean_future_and_supervises_actions_only():
    p = _policy(id_probe="flow", lambda_action=1.0)
    c = p.config
    assert c.targets == () and [g for g, _ in p.net.layout()] == ["image", "flow", "action"]
    batch = _batch(c)
    loss, errors, _ = p.losses(batch, generator=torch.Generator().manual_seed(1))
    assert set(errors) == {"action"}
    torch.testing.assert_close(loss, errors["action"].mean())
    # the ground-truth flow is an input: changing it changes the action prediction
    a1 = p.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    batch[FUTURE_FLOW_LATENT] = batch[FUTURE_FLOW_LATENT] + 1.0
    a2 = p.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(a1, a2)
    assert FUTURE_FLOW_LATENT in p.target_keys() and FUTURE_VIDEO_LATENT not in p.target_keys()


def test_attention_is_bidirectional_between_flow_and_action():
    p = _policy(variant="flomo")
    c = p.config
    batch = _batch(c)
    tau = torch.full((B,), 0.5)
    obs = p.observation_latents(batch)
    fut = {"flow": batch[FUTURE_FLOW_LATENT]}
    out1 = p.net(obs, fut, batch[keys.ACTION], tau)
    out2 = p.net(obs, fut, batch[keys.ACTION] + 1.0, tau)  # actions change -> flow output changes
    assert not torch.allclose(out1["flow"], out2["flow"])
    out3 = p.net(obs, {"flow": fut["flow"] + 1.0}, batch[keys.ACTION], tau)
    assert not torch.allclose(out1["action"], out3["action"])


def test_sampling_uses_n_steps_on_the_shifted_grid_and_is_deterministic():
    p = _policy(variant="flomo_video")
    c = p.config
    batch = _batch(c, b=2)
    seen = []
    forward = p.net.forward

    def spy(obs, futures, actions, tau, *a, **k):
        seen.append(float(tau[0]))
        return forward(obs, futures, actions, tau, *a, **k)

    p.net.forward = spy
    out = p.sample(batch, generator=torch.Generator().manual_seed(0))
    assert len(seen) == c.num_inference_steps == 10 and c.shift == 5.0
    torch.testing.assert_close(torch.tensor(seen), time_grid(10, 5.0)[:-1].float())
    assert out["action"].shape == (2, c.chunk_size, c.action_dim)
    assert out["flow"].shape == out["video"].shape == (2, len(c.flow_frames), c.latent_channels, c.latent_size,
                                                       c.latent_size)
    p.net.forward = forward
    a = p.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, out["action"])


def test_select_action_executes_the_whole_chunk_before_replanning():
    p = _policy()
    calls = []
    orig = p.predict_action_chunk

    def counted(obs, **k):
        calls.append(1)
        return orig(obs, **k)

    p.predict_action_chunk = counted
    batch = _batch(p.config, b=1)
    for _ in range(p.config.chunk_size + 1):
        p.select_action(batch)
    assert len(calls) == 2


def test_human_samples_see_only_the_first_view():
    p = _policy(cameras=("head", "wrist_left"))
    batch = _batch(p.config)
    batch[keys.EMBODIMENT] = ["human", "robot", "human", "robot"]
    tau = torch.full((B,), 0.3)
    fut = {"flow": batch[FUTURE_FLOW_LATENT]}
    valid = p._prefix_valid(batch, B)
    assert valid.tolist() == [[True, False], [True, True], [True, False], [True, True]]
    obs = p.observation_latents(batch)
    out1 = p.net(obs, fut, batch[keys.ACTION], tau, None, valid)
    obs2 = obs.clone()
    obs2[:, 1] += 5.0  # change the wrist view
    out2 = p.net(obs2, fut, batch[keys.ACTION], tau, None, valid)
    torch.testing.assert_close(out1["action"][[0, 2]], out2["action"][[0, 2]])
    assert not torch.allclose(out1["action"][[1, 3]], out2["action"][[1, 3]])


def test_text_cross_attention_conditions_the_output():
    p = _policy(text_encoder="hashing")
    batch = _batch(p.config)
    g = torch.Generator().manual_seed(0)
    a1 = p.predict_action_chunk(batch, generator=g)
    batch[keys.TASK] = ["close the cabinet door"] * B
    a2 = p.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(a1, a2)
    assert keys.TASK in p.input_keys()


def test_raw_images_are_encoded_by_the_frozen_encoder():
    from wamlab.encoders.reconstruction import PRESETS, ConvAutoencoder

    p = _policy()
    enc = ConvAutoencoder(PRESETS["test"]).eval()
    p.set_encoder(enc)
    batch = _batch(p.config, b=2)
    img = torch.rand(2, 1, 3, 32, 32)
    del batch[obs_latent_key("head")]
    batch[keys.image_key("head")] = img
    torch.testing.assert_close(p.observation_latents(batch)[:, 0], enc.encode(img[:, -1]))
    assert all(k.startswith("net.") for k in p.state_dict())


def test_registry_and_config_validation():
    p = make_policy("flomo", preset="test", device="cpu")
    assert isinstance(p, FlomoPolicy)
    for bad, field in (({"variant": "video"}, "variant"), ({"flow_frames": (5, 16)}, "flow_frames"),
                       ({"patch": 3}, "patch"), ({"id_probe": "rgb"}, "id_probe"), ({"state_dim": 4}, "state_dim")):
        with pytest.raises(ValueError, match=f"FlomoConfig.{field}"):
            FlomoConfig.from_preset("test", **bad)
    paper = FlomoConfig.from_preset("paper")
    assert (paper.dim, paper.n_layers, paper.n_heads, paper.dim // paper.n_heads) == (3072, 30, 24, 128)
    assert (paper.latent_channels, paper.latent_size, paper.num_inference_steps, paper.shift) == (16, 16, 10, 5.0)
    assert (paper.lambda_flow, paper.lambda_action, paper.chunk_size) == (1.0, 0.1, 16)


def test_training_reduces_the_loss_on_a_fixed_batch():
    p = _policy()
    batch = _batch(p.config, b=8)
    opt = torch.optim.Adam(p.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    first = float(p.losses(batch, generator=torch.Generator().manual_seed(0))[0].detach())
    for _ in range(60):
        loss, _, _ = p.losses(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = float(p.losses(batch, generator=torch.Generator().manual_seed(0))[0].detach())
    assert last < 0.8 * first
