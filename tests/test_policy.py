"""Tests for wamlab.policy: config validation, registry, action queue, temporal ensembling."""

import dataclasses
import json

import pytest
import torch
from torch import nn

from wamlab import keys
from wamlab.policy import (
    Policy,
    PolicyConfig,
    TemporalEnsembler,
    make_config,
    make_policy,
    offline_temporal_ensemble,
    policy_names,
    register_policy,
)


@dataclasses.dataclass
class CounterConfig(PolicyConfig):
    name: str = "test_counter"


@register_policy("test_counter")
class CounterPolicy(Policy):
    """Chunk k (k-th call of predict_action_chunk) is 100 * k + position, for every action dim."""

    config_class = CounterConfig

    def __init__(self, config):
        super().__init__(config)
        self.w = nn.Parameter(torch.zeros(()))
        self.calls = 0

    def forward(self, batch):
        loss = (self.w - 1.0) ** 2
        return loss, {"loss": loss.item()}

    def predict_action_chunk(self, obs):
        b = obs[keys.OBS_STATE].shape[0]
        c = self.config
        chunk = 100.0 * self.calls + torch.arange(c.chunk_size, dtype=torch.float32)
        self.calls += 1
        return chunk.view(1, -1, 1).expand(b, c.chunk_size, c.action_dim).clone()


def _obs(b=2, s=3):
    return {keys.OBS_STATE: torch.zeros(b, s), keys.image_key("head"): torch.zeros(b, 3, 8, 8)}


# ---------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "change, field",
    [
        ({"chunk_size": 0}, "chunk_size"),
        ({"chunk_size": 4, "n_action_steps": 5}, "n_action_steps"),
        ({"n_action_steps": 0}, "n_action_steps"),
        ({"action_dim": 0}, "action_dim"),
        ({"state_dim": -1}, "state_dim"),
        ({"action_dim": 2.5}, "action_dim"),
        ({"cameras": "head"}, "cameras"),
        ({"cameras": ("head", "a.b")}, "cameras"),
        ({"cameras": ("head", "head")}, "cameras"),
        ({"device": "nonsense"}, "device"),
        ({"temporal_ensemble_m": 0.1}, "temporal_ensemble_m"),  # needs n_action_steps == 1
        ({"temporal_ensemble_m": float("nan"), "n_action_steps": 1}, "temporal_ensemble_m"),
        ({"preset": ""}, "preset"),
    ],
)
def test_config_validation_names_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        PolicyConfig(**change)


def test_config_dict_roundtrip_through_json():
    cfg = PolicyConfig(chunk_size=8, n_action_steps=1, cameras=("head", "wrist_left"), temporal_ensemble_m=0.01)
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data["cameras"] == ["head", "wrist_left"]
    back = PolicyConfig.from_dict(data)
    assert back == cfg and isinstance(back.cameras, tuple)
    with pytest.raises(ValueError, match="bogus"):
        PolicyConfig.from_dict({**data, "bogus": 1})


def test_presets_and_make_config():
    cfg = make_config("bc", "paper", action_dim=14)
    assert cfg.preset == "paper" and cfg.action_dim == 14 and len(cfg.cameras) == 3
    with pytest.raises(ValueError, match="preset"):
        make_config("bc", "huge")


# ---------------------------------------------------------------------------- registry


def test_registry():
    assert {"bc", "test_counter"} <= set(policy_names())
    p = make_policy("test_counter", action_dim=2, state_dim=3, chunk_size=4, n_action_steps=2, device="cpu")
    assert isinstance(p, CounterPolicy) and p.name == "test_counter"
    with pytest.raises(ValueError, match="unknown policy 'nope'.*bc"):
        make_policy("nope")
    with pytest.raises(ValueError, match="already registered"):

        @register_policy("test_counter")
        class Other(Policy):  # noqa: F841
            pass

    with pytest.raises(TypeError, match="CounterConfig"):
        CounterPolicy(PolicyConfig())


def test_check_batch_names_the_missing_key():
    p = make_policy("test_counter", cameras=("head", "wrist_left"), device="cpu")
    with pytest.raises(KeyError, match="observation.images.wrist_left"):
        p.check_batch(_obs(), training=False)
    with pytest.raises(KeyError, match="'action'"):
        p.check_batch({**_obs(), keys.image_key("wrist_left"): torch.zeros(2, 3, 8, 8)}, training=True)


# ---------------------------------------------------------------------------- select_action


def test_action_queue_executes_n_action_steps_then_replans():
    p = make_policy("test_counter", action_dim=2, state_dim=3, chunk_size=5, n_action_steps=3, device="cpu")
    got = [p.select_action(_obs())[0, 0].item() for _ in range(7)]
    assert got == [0, 1, 2, 100, 101, 102, 200]
    p.reset()
    assert p.select_action(_obs())[0, 0].item() == 300  # queue dropped, a fresh chunk
    assert p.select_action(_obs()).shape == (2, 2)


def test_select_action_with_temporal_ensembling_matches_the_ensembler():
    p = make_policy("test_counter", action_dim=1, state_dim=3, chunk_size=4, n_action_steps=1,
                    temporal_ensemble_m=0.5, device="cpu")
    got = torch.stack([p.select_action(_obs(b=1)) for _ in range(6)])  # [T, 1, 1]
    chunks = [100.0 * k + torch.arange(4.0).view(1, 4, 1) for k in range(6)]
    assert torch.allclose(got, offline_temporal_ensemble(chunks, 0.5))


def test_select_action_checks_the_chunk_shape():
    class Bad(CounterPolicy):
        def predict_action_chunk(self, obs):
            return torch.zeros(1, 3, 1)

    p = Bad(CounterConfig(chunk_size=4, n_action_steps=2, action_dim=1))
    with pytest.raises(RuntimeError, match=r"expected \[B, 4, 1\]"):
        p.select_action(_obs(b=1))


# ---------------------------------------------------------------------------- temporal ensembling


@pytest.mark.parametrize("horizon, steps, m", [(1, 5, 0.1), (4, 3, 0.01), (5, 17, 0.3), (8, 30, 0.0),
                                               (6, 20, -0.2), (16, 40, 2.0)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_online_ensemble_equals_offline_exactly(horizon, steps, m, dtype):
    g = torch.Generator().manual_seed(horizon * 100 + steps)
    chunks = [torch.randn(3, horizon, 2, generator=g, dtype=dtype) for _ in range(steps)]
    ens = TemporalEnsembler(m, horizon)
    online = torch.stack([ens.update(c) for c in chunks])
    offline = offline_temporal_ensemble(chunks, m)
    assert online.dtype == dtype and online.shape == (steps, 3, 2)
    assert torch.equal(online, offline)
    # and both are the weighted mean of the formula (vectorised, up to rounding)
    for t in range(steps):
        preds = torch.stack([chunks[s][:, t - s] for s in range(max(0, t - horizon + 1), t + 1)])
        w = torch.exp(-m * torch.arange(len(preds), dtype=torch.float64)).to(dtype).view(-1, 1, 1)
        assert torch.allclose(online[t], (w * preds).sum(0) / w.sum(), rtol=1e-5, atol=1e-6)


def test_ensemble_reset_and_weight_direction():
    # chunk predicted at step s is the constant s: with a large m the oldest prediction dominates
    horizon = 4
    ens = TemporalEnsembler(20.0, horizon)
    out = [ens.update(torch.full((1, horizon, 1), float(s), dtype=torch.float64)).item() for s in range(8)]
    oldest = [max(0, t - horizon + 1) for t in range(8)]
    assert out == pytest.approx(oldest, abs=1e-6)
    ens.reset()
    assert ens.update(torch.full((1, horizon, 1), 7.0, dtype=torch.float64)).item() == 7.0
    with pytest.raises(ValueError, match="chunk must be"):
        ens.update(torch.zeros(1, horizon + 1, 1))
    with pytest.raises(ValueError, match="reset"):
        ens.update(torch.zeros(2, horizon, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="m must be"):
        TemporalEnsembler(float("inf"), 4)
