"""Tests for wamlab.train: the loop, checkpoints, bit-for-bit resume, DDP, the CLI and the bench."""

import dataclasses
import json
import subprocess
import sys
import textwrap

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from wamlab import cli, keys, train_bench
from wamlab.checkpoint import load_checkpoint
from wamlab.cli import parse_overrides
from wamlab.policy import Policy, PolicyConfig, make_policy, register_policy
from wamlab.train import (
    EMA,
    EpochSampler,
    TrainConfig,
    latest_checkpoint,
    load_policy,
    lr_factor,
    train,
)

H, A, S, IMG = 4, 3, 5, 16


pytestmark = pytest.mark.usefixtures("one_thread")


class Windows(torch.utils.data.Dataset):
    """Synthetic WindowDataset-like samples; the action chunk is a function of the state."""

    def __init__(self, n=44, drop=(), crash_after=None, seed=7):
        g = torch.Generator().manual_seed(seed)
        self.state = torch.randn(n, S, generator=g)
        self.img = torch.rand(n, 3, IMG, IMG, generator=g)
        mix = torch.randn(S, H * A, generator=torch.Generator().manual_seed(11))  # the same task for every seed
        self.action = (self.state @ mix).view(n, H, A).tanh()
        self.drop, self.crash_after, self.calls = set(drop), crash_after, 0

    def __len__(self):
        return len(self.state)

    def __getitem__(self, i):
        self.calls += 1
        if self.crash_after is not None and self.calls > self.crash_after:
            raise RuntimeError("simulated crash")
        out = {keys.OBS_STATE: self.state[i], keys.image_key("head"): self.img[i], keys.ACTION: self.action[i],
               keys.pad_key(keys.ACTION): torch.zeros(H, dtype=torch.bool), keys.TASK: "pick the apple"}
        for k in self.drop:
            out.pop(k)
        return out


class ScaleNormalizer:
    def __init__(self):
        self.calls = 0

    def normalize(self, batch):
        self.calls += 1
        return {**batch, keys.ACTION: batch[keys.ACTION] * 2.0}

    def state_dict(self):
        return {"modes": {"action": "scale"}, "scale": 2.0}


def _bc(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = dict(chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG, vision_width=4,
               vision_out_dim=8, num_keypoints=4, state_hidden=8, hidden_dim=16, device="cpu")
    cfg.update(kw)
    return make_policy("bc", **cfg)


def _cfg(out=None, **kw):
    base = dict(steps=20, batch_size=8, lr=3e-3, warmup_steps=3, log_every=2, progress=False, seed=5,
                out_dir=str(out) if out is not None else None)
    base.update(kw)
    return TrainConfig(**base)


def _weights(path):
    return load_checkpoint(path)[0]


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------- pieces


def test_lr_schedules():
    cfg = TrainConfig(steps=10, warmup_steps=2, schedule="cosine", min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(10)]
    assert f[:3] == [0.5, 1.0, 1.0] and f[9] > 0.1 and all(a >= b for a, b in zip(f[1:], f[2:]))
    assert lr_factor(10, cfg) == pytest.approx(0.1)
    lin = TrainConfig(steps=10, schedule="linear")
    assert lr_factor(0, lin) == 1.0 and lr_factor(5, lin) == pytest.approx(0.5)
    assert {lr_factor(s, TrainConfig(steps=10, schedule="constant")) for s in range(10)} == {1.0}


@pytest.mark.parametrize("change, field", [({"steps": 0}, "steps"), ({"lr": -1.0}, "lr"),
                                           ({"schedule": "step"}, "schedule"), ({"grad_clip": 0}, "grad_clip"),
                                           ({"ema_decay": 1.0}, "ema_decay"), ({"batch_size": 2.0}, "batch_size"),
                                           ({"device": "gpu7"}, "device"), ({"amp_dtype": "fp8"}, "amp_dtype")])
def test_train_config_validation_names_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**change)


def test_epoch_sampler_is_a_function_of_seed_and_step():
    s = EpochSampler(10, seed=3)
    epoch0 = [i for step in range(3) for i in s.batch_indices(step, 3)]
    assert sorted(epoch0) == sorted(set(epoch0)) and len(epoch0) == 9  # one remainder dropped
    fresh = EpochSampler(10, seed=3)
    assert fresh.batch_indices(7, 3) == s.batch_indices(7, 3)  # mid-epoch, no history needed
    assert s.batch_indices(3, 3) != s.batch_indices(0, 3) or s.batch_indices(4, 3) != s.batch_indices(1, 3)
    assert EpochSampler(10, seed=4).batch_indices(0, 3) != s.batch_indices(0, 3)
    with pytest.raises(ValueError, match="fewer than one global batch"):
        s.batch_indices(0, 11)


def test_ema_tracks_the_weights():
    m = nn.Linear(2, 2)
    ema = EMA(m, 0.5)
    old = m.weight.detach().clone()
    with torch.no_grad():
        m.weight.add_(2.0)
    ema.update()
    assert torch.allclose(ema.state_dict()["weight"], old + 1.0)


def test_parse_overrides():
    pol, trn = parse_overrides(["lr=3e-4", "policy.cameras=head,wrist_left", "hidden_dim=64", "device=cpu",
                                "train.seed=2", "grad_clip=none"],
                               {"cameras": ("head",), "hidden_dim": 256, "device": "auto"},
                               {"lr": 1e-4, "seed": 0, "device": None, "grad_clip": 1.0})
    assert pol == {"cameras": ("head", "wrist_left"), "hidden_dim": 64, "device": "cpu"}
    assert trn == {"lr": 3e-4, "seed": 2, "device": "cpu", "grad_clip": None}
    with pytest.raises(ValueError, match="no such field"):
        parse_overrides(["nope=1"], {}, {})


# ---------------------------------------------------------------------------- the loop


def test_train_writes_metrics_and_checkpoints(tmp_path):
    norm = ScaleNormalizer()
    res = train(_bc(), Windows(), _cfg(tmp_path, steps=12, save_every=5, ema_decay=0.9, keep_checkpoints=2),
                normalizer=norm)
    assert res.step == 12 and res.start_step == 0 and norm.calls == 12
    assert res.history[0]["loss"] > res.history[-1]["loss"]
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10, 12]
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert {"step", "epoch", "lr", "loss", "l1", "mse", "grad_norm", "samples_per_s"} <= set(header)
    # keep_checkpoints=2: step 5 was removed, 10 and the final 12 remain
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_00000010", "step_00000012"]
    assert latest_checkpoint(tmp_path) == res.checkpoint == tmp_path / "checkpoints" / "step_00000012"
    weights, config, extra = load_checkpoint(res.checkpoint)
    assert config["policy"]["name"] == "bc" and config["policy"]["config"]["hidden_dim"] == 16
    assert config["train"]["steps"] == 12 and config["train"]["ema_decay"] == 0.9
    assert extra["step"] == 12 and extra["normalization"] == norm.state_dict()
    files = {p.name for p in res.checkpoint.iterdir()}
    assert {"model.safetensors", "config.json", "extra.json", "ema.safetensors", "training_state.pt"} <= files
    policy, stats = load_policy(tmp_path)  # the run folder -> its newest checkpoint, EMA weights
    assert stats == norm.state_dict() and not policy.training
    ema = load_file(res.checkpoint / "ema.safetensors")
    assert _same(policy.state_dict(), ema) and not _same(ema, weights)
    raw, _ = load_policy(res.checkpoint, use_ema=False, config_overrides={"n_action_steps": 1,
                                                                          "temporal_ensemble_m": 0.1})
    assert _same(raw.state_dict(), weights) and raw.config.temporal_ensemble_m == 0.1


def test_resume_is_bit_for_bit(tmp_path):
    cfg = dict(ema_decay=0.9, save_every=5)
    # dropout draws from the RNG; 44 samples / 8 = 5 batches per epoch, so epochs turn at steps 5, 10, 15
    straight = train(_bc(dropout=0.2), Windows(), _cfg(tmp_path / "a", **cfg))
    # run 2: crashes during step 13 (after the step-10 checkpoint and the rows of steps 12)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_bc(dropout=0.2), Windows(crash_after=12 * 8 + 3), _cfg(tmp_path / "b", **cfg))
    assert latest_checkpoint(tmp_path / "b").name == "step_00000010"
    # resumed from 10 on a freshly initialised (different) policy; stopped after 4 steps (mid-epoch, at 14)
    part = train(_bc(seed=99, dropout=0.2), Windows(), _cfg(tmp_path / "b", max_steps_per_run=4, **cfg))
    assert (part.start_step, part.step) == (10, 14)
    final = train(_bc(seed=98, dropout=0.2), Windows(), _cfg(tmp_path / "b", **cfg))
    assert (final.start_step, final.step) == (14, 20)
    assert _same(_weights(straight.checkpoint), _weights(final.checkpoint))
    assert _same(load_file(straight.checkpoint / "ema.safetensors"), load_file(final.checkpoint / "ema.safetensors"))
    # the metric log is the uninterrupted run's (rows after the crash's checkpoint were dropped)
    rows = {k: [json.loads(x) for x in (tmp_path / k / "metrics.jsonl").read_text().splitlines()] for k in "ab"}
    assert [r["step"] for r in rows["b"]] == [r["step"] for r in rows["a"]] == list(range(2, 21, 2))
    assert [r["loss"] for r in rows["b"]] == [r["loss"] for r in rows["a"]]
    again = train(_bc(dropout=0.2), Windows(), _cfg(tmp_path / "b", **cfg))  # already complete: no-op
    assert again.step == again.start_step == 20


def test_resume_refuses_another_policy_or_config(tmp_path):
    train(_bc(), Windows(), _cfg(tmp_path, steps=2))

    @dataclasses.dataclass
    class TinyConfig(PolicyConfig):
        name: str = "test_tiny"

    @register_policy("test_tiny")
    class Tiny(Policy):
        config_class = TinyConfig

        def __init__(self, config):
            super().__init__(config)
            self.lin = nn.Linear(config.state_dim, config.chunk_size * config.action_dim)

        def forward(self, batch):
            pred = self.lin(batch[keys.OBS_STATE]).view(-1, self.config.chunk_size, self.config.action_dim)
            loss = (pred - batch[keys.ACTION]).square().mean()
            return loss, {"loss": loss.item()}

    tiny = make_policy("test_tiny", chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, cameras=(), device="cpu")
    with pytest.raises(ValueError, match="written by policy 'bc', not 'test_tiny'"):
        train(tiny, Windows(), _cfg(tmp_path, steps=4))
    with pytest.raises(ValueError, match="hidden_dim: checkpoint 16, now 32"):
        train(_bc(hidden_dim=32), Windows(), _cfg(tmp_path, steps=4))
    with pytest.raises(ValueError, match="resume=True"):
        train(_bc(), Windows(), _cfg(tmp_path, steps=4), resume=False)
    res = train(tiny, Windows(), _cfg(tmp_path / "tiny", steps=3, log_every=1))  # a policy without images
    assert res.step == 3


def test_missing_batch_key_is_named():
    with pytest.raises(KeyError, match="observation.images.head"):
        train(_bc(), Windows(drop=[keys.image_key("head")]), _cfg(steps=2))
    with pytest.raises(ValueError, match="fewer than one global batch"):
        train(_bc(), Windows(n=4), _cfg(steps=2))


# ---------------------------------------------------------------------------- modules that are not policies


@dataclasses.dataclass
class _RegressionConfig:
    width: int = H * A

    def to_dict(self):
        return dataclasses.asdict(self)


class _Regression(nn.Module):
    """Not a Policy: a noisy linear regression with the loop's training contract, a parameter
    kept out of weight decay, and an ``after_step`` that records each call and keeps a
    running average of the weights in a buffer."""

    name = "test_regression"

    def __init__(self, seed=0):
        super().__init__()
        self.config = _RegressionConfig()
        torch.manual_seed(seed)
        self.lin = nn.Linear(S, H * A)
        self.scale = nn.Parameter(torch.ones(2, 2))  # no gradient signal: only weight decay could move it
        self.register_buffer("average", torch.zeros(H * A, S))
        self.register_buffer("steps_seen", torch.zeros((), dtype=torch.long))
        self.calls = []

    def no_weight_decay(self):
        return ["scale"]

    def forward(self, batch):
        noisy = batch[keys.OBS_STATE] + 0.1 * torch.randn(batch[keys.OBS_STATE].shape)  # the loop's RNG
        pred = self.lin(noisy).view(-1, H, A)
        loss = (pred - batch[keys.ACTION]).square().mean() + 0.0 * self.scale.sum()
        return loss, {"loss": loss.item()}

    def after_step(self, step):
        self.calls.append((step, self.lin.weight.detach().clone()))
        self.average.lerp_(self.lin.weight.detach(), 0.5)
        self.steps_seen.fill_(step)


def test_after_step_is_called_once_per_optimizer_step_with_the_step_count(tmp_path):
    model = _Regression()
    res = train(model, Windows(), _cfg(tmp_path, steps=6, weight_decay=0.5))
    assert res.step == 6 and [step for step, _ in model.calls] == [1, 2, 3, 4, 5, 6]
    # each call sees the weights after that step's optimizer update
    assert torch.equal(model.calls[-1][1], model.lin.weight.detach())
    assert all(not torch.equal(a, b) for (_, a), (_, b) in zip(model.calls, model.calls[1:]))
    # no_weight_decay() kept `scale` out of the decay that moves the other weights
    assert torch.equal(model.scale.detach(), torch.ones(2, 2))
    weights, config, _ = load_checkpoint(res.checkpoint)
    assert config["policy"] == {"name": "test_regression", "config": {"width": H * A}}
    assert int(weights["steps_seen"]) == 6 and torch.equal(weights["average"], model.average)


def test_a_module_with_after_step_resumes_bit_for_bit(tmp_path):
    straight = _Regression()
    train(straight, Windows(), _cfg(tmp_path / "a", steps=8, save_every=2))
    first = _Regression()
    part = train(first, Windows(), _cfg(tmp_path / "b", steps=8, save_every=2, max_steps_per_run=3))
    assert (part.start_step, part.step) == (0, 3)
    resumed = _Regression(seed=99)  # other initial weights: the checkpoint replaces them
    final = train(resumed, Windows(), _cfg(tmp_path / "b", steps=8, save_every=2))
    assert (final.start_step, final.step) == (3, 8)
    assert [step for step, _ in resumed.calls] == [4, 5, 6, 7, 8]
    assert _same(straight.state_dict(), resumed.state_dict())


def test_param_groups_honour_no_weight_decay():
    from wamlab.optim import param_groups

    model = _Regression()
    decay, rest = param_groups(model, 0.1)
    assert decay["weight_decay"] == 0.1 and rest["weight_decay"] == 0.0
    assert {id(p) for p in decay["params"]} == {id(model.lin.weight)}
    assert {id(p) for p in rest["params"]} == {id(model.lin.bias), id(model.scale)}
    model.no_weight_decay = lambda: ["scale", "nope"]
    with pytest.raises(ValueError, match="names no parameter \\['nope'\\]"):
        param_groups(model, 0.1)


def test_train_names_what_a_module_lacks():
    with pytest.raises(TypeError, match="lacks a string `name` and a `config` with to_dict"):
        train(nn.Linear(S, 2), Windows(), _cfg(steps=1))
    with pytest.raises(TypeError, match="nn.Module"):
        train(object(), Windows(), _cfg(steps=1))


def test_distributed_false_trains_alone_under_torchrun_env(tmp_path, monkeypatch):
    # what torchrun sets: with distributed=True train() would wait for a second process here
    for name, value in {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1", "MASTER_ADDR": "127.0.0.1",
                        "MASTER_PORT": "1"}.items():
        monkeypatch.setenv(name, value)
    res = train(_Regression(), Windows(), _cfg(tmp_path, steps=2, distributed=False))
    assert res.world_size == 1 and res.step == 2 and latest_checkpoint(tmp_path) is not None  # rank 1 wrote
    assert not torch.distributed.is_initialized()
    with pytest.raises(ValueError, match="TrainConfig.distributed"):
        TrainConfig(distributed="no")


def test_mixture_sampler_fixes_the_share_of_each_source():
    from wamlab.sampling import MixtureSampler

    sampler = MixtureSampler([10, 3], [0.75, 0.25], seed=1)
    assert sampler.counts(8) == [6, 2] and sampler.counts(4) == [3, 1]
    batches = [sampler.batch_indices(step, 8) for step in range(6)]
    for batch in batches:
        assert len(batch) == 8 and all(0 <= i < 10 for i in batch[:6]) and all(10 <= i < 13 for i in batch[6:])
    # each source is a stream of shuffled epochs: 5 steps x 6 = 30 = three epochs of the 10 frames,
    # and the 3-sample source (smaller than two batches' worth) is read across epoch ends
    stream = [i for batch in batches[:5] for i in batch[:6]]
    assert all(sorted(stream[e * 10:(e + 1) * 10]) == list(range(10)) for e in range(3))
    flow = [i for batch in batches for i in batch[6:]]
    assert all(sorted(flow[e * 3:(e + 1) * 3]) == [10, 11, 12] for e in range(4))
    # a function of (seed, step): a fresh sampler gives the same batch mid-stream
    assert MixtureSampler([10, 3], [0.75, 0.25], seed=1).batch_indices(4, 8) == batches[4]
    assert MixtureSampler([10, 3], [0.75, 0.25], seed=2).batch_indices(4, 8) != batches[4]
    with pytest.raises(ValueError, match="one share per source"):
        MixtureSampler([10], [0.5, 0.5])


# ---------------------------------------------------------------------------- validation, plateau, best checkpoint


def _val_cfg(out, **kw):
    base = dict(steps=400, lr=3e-3, schedule="constant", eval_every=5, patience=3, log_every=5)
    base.update(kw)
    return _cfg(out, **base)


def _reference_stop(curve_vals, patience, min_delta):
    """Index of the evaluation at which the plateau rule stops (None: never), replayed naively."""
    ref, since = None, 0
    for i, v in enumerate(curve_vals):
        if ref is None or v < ref * (1 - min_delta):  # positive losses here
            ref, since = v, 0
        else:
            since += 1
        if since >= patience:
            return i
    return None


def _reference_val_loss(policy, val, batch_size, max_batches, seed):
    """The held-out loss by hand: eval mode, no grad, every RNG seeded as documented."""
    import random

    import numpy as np

    from wamlab.train import mix_seed
    from wamlab.validation import VAL_SEED_TAG as _VAL_SEED_TAG

    s = mix_seed(seed, _VAL_SEED_TAG)
    random.seed(s)
    np.random.seed(s % 2**32)  # noqa: NPY002 - the global NumPy RNG, as train() seeds it
    torch.manual_seed(s)
    policy.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for b in range(max_batches):
            idx = list(range(b * batch_size, min((b + 1) * batch_size, len(val))))
            if not idx:
                break
            batch = torch.utils.data.default_collate([val[i] for i in idx])
            total += float(policy(batch)[0]) * len(idx)
            count += len(idx)
    return total / count


def test_plateau_stop_keeps_the_best_checkpoint(tmp_path):
    from wamlab.evaluate import load_for_eval
    from wamlab.train import best_checkpoint

    val = Windows(n=24, seed=8)
    cfg = _val_cfg(tmp_path, save_every=5)  # a step checkpoint at every evaluation, to compare with
    res = train(_bc(), Windows(), cfg, val_dataset=val)
    vals = [e["val_loss"] for e in res.curve]
    assert res.stop_reason == "plateau" and res.converged is True and res.step < cfg.steps
    assert [e["step"] for e in res.curve] == list(range(5, res.step + 1, 5))
    assert _reference_stop(vals, cfg.patience, cfg.min_delta) == len(vals) - 1  # stopped at the first chance
    i_best = min(range(len(vals)), key=vals.__getitem__)
    assert res.best_step == res.curve[i_best]["step"] < res.step and res.best_val_loss == vals[i_best]
    # the best checkpoint holds exactly the weights of that step; loading the run gives them
    best = best_checkpoint(tmp_path)
    assert best == res.best_checkpoint == tmp_path / "checkpoints" / f"best_{res.best_step:08d}"
    assert [p.name for p in (tmp_path / "checkpoints").iterdir() if p.name.startswith("best_")] == [best.name]
    step_w = _weights(tmp_path / "checkpoints" / f"step_{res.best_step:08d}")
    assert _same(_weights(best), step_w) and not _same(_weights(res.checkpoint), step_w)
    policy, _ = load_policy(tmp_path)
    assert _same(policy.state_dict(), step_w)
    newest, _ = load_policy(tmp_path, best=False)
    assert _same(newest.state_dict(), _weights(res.checkpoint))
    assert load_for_eval(tmp_path, normalizer="identity", device="cpu")[2] == best
    # each recorded value is the held-out loss of that step's weights, computed by hand
    ref = _bc()
    ref.load_state_dict(step_w)
    assert _reference_val_loss(ref, val, cfg.batch_size, cfg.val_batches, cfg.seed) == pytest.approx(
        res.best_val_loss, rel=1e-6)
    # the learning curve in the metric log and the summary file
    rows = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    logged = [(r["step"], r["train_loss"], r["val_loss"]) for r in rows if "val_loss" in r]
    assert logged == [(e["step"], e["train_loss"], e["val_loss"]) for e in res.curve]
    assert "val_loss" in (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    summary = json.loads((tmp_path / "training_summary.json").read_text())
    assert summary == json.loads(json.dumps(res.summary_dict()))
    assert summary["stop_step"] == res.step and summary["max_steps"] == 400 and summary["stop_reason"] == "plateau"
    assert "stopped on a plateau" in res.summary() and f"at step {res.best_step}" in res.summary()
    # the run is complete: calling it again trains nothing and reports the same
    again = train(_bc(), Windows(), cfg, val_dataset=val)
    assert again.step == again.start_step == res.step and again.stop_reason == "plateau"
    assert again.curve == res.curve and again.best_step == res.best_step


def test_a_run_still_improving_at_the_cap_is_not_converged(tmp_path):
    res = train(_bc(), Windows(), _val_cfg(tmp_path / "v", steps=12, eval_every=4, lr=1e-2),
                val_dataset=Windows(n=24, seed=8))
    assert [e["step"] for e in res.curve] == [4, 8, 12]
    vals = [e["val_loss"] for e in res.curve]
    assert vals[2] < vals[1] < vals[0]  # still improving
    assert (res.stop_reason, res.converged, res.best_step) == ("max_steps", False, 12)
    assert "not converged" in res.summary()
    assert json.loads((tmp_path / "v" / "training_summary.json").read_text())["converged"] is False
    # steps not a multiple of eval_every: the last step is evaluated too
    odd = train(_bc(), Windows(), _val_cfg(None, steps=10, eval_every=4), val_dataset=Windows(n=24, seed=8))
    assert [e["step"] for e in odd.curve] == [4, 8, 10]
    # without validation: no verdict, no best checkpoint, the summary says so
    plain = train(_bc(), Windows(), _cfg(tmp_path / "p", steps=4))
    assert (plain.stop_reason, plain.converged, plain.best_step, plain.curve) == ("max_steps", None, None, [])
    assert "no validation" in plain.summary()
    summary = json.loads((tmp_path / "p" / "training_summary.json").read_text())
    assert summary["converged"] is None and summary["best_step"] is None
    assert not any(p.name.startswith("best_") for p in (tmp_path / "p" / "checkpoints").iterdir())
    policy, _ = load_policy(tmp_path / "p")  # no best checkpoint: the newest
    assert _same(policy.state_dict(), _weights(plain.checkpoint))


def test_resume_with_validation_is_bit_for_bit(tmp_path):
    val = Windows(n=24, seed=8)
    cfg = dict(lr=2e-2, save_every=20, ema_decay=0.9)
    straight = train(_bc(dropout=0.2), Windows(), _val_cfg(tmp_path / "a", **cfg), val_dataset=val)
    assert straight.stop_reason == "plateau" and 60 < straight.step < 400
    stop = straight.step
    # crash during the step after the last evaluation before the stop (best checkpoints of steps
    # after the newest step checkpoint may exist then), resume for 7 steps (mid evaluation window)
    crash = stop - 4
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_bc(dropout=0.2), Windows(crash_after=(crash - 1) * 8 + 3), _val_cfg(tmp_path / "b", **cfg),
              val_dataset=val)
    resumed_at = latest_checkpoint(tmp_path / "b").name
    bests = [int(p.name[5:]) for p in (tmp_path / "b" / "checkpoints").iterdir() if p.name.startswith("best_")]
    assert max(bests) > int(resumed_at[5:])  # a best written after the newest step checkpoint: replayed
    part = train(_bc(seed=99, dropout=0.2), Windows(), _val_cfg(tmp_path / "b", max_steps_per_run=7, **cfg),
                 val_dataset=val)
    assert part.start_step == int(resumed_at[5:]) and part.step == part.start_step + 7
    assert part.stop_reason == "max_steps_per_run" and part.converged is None
    final = train(_bc(seed=98, dropout=0.2), Windows(), _val_cfg(tmp_path / "b", **cfg), val_dataset=val)
    assert final.step == stop and final.stop_reason == "plateau"
    assert final.curve == straight.curve and final.best_step == straight.best_step
    assert _same(_weights(straight.checkpoint), _weights(final.checkpoint))
    assert _same(_weights(straight.best_checkpoint), _weights(final.best_checkpoint))
    assert _same(load_file(straight.best_checkpoint / "ema.safetensors"),
                 load_file(final.best_checkpoint / "ema.safetensors"))
    summaries = [(tmp_path / k / "training_summary.json").read_text() for k in "ab"]
    assert summaries[0] == summaries[1]
    # the curve in the metric log (the paused call adds a row of its own at its last step)
    logged = {k: [(r["step"], r["train_loss"], r["val_loss"]) for r in map(json.loads, (
        tmp_path / k / "metrics.jsonl").read_text().splitlines()) if "val_loss" in r] for k in "ab"}
    assert logged["a"] == logged["b"] == [(e["step"], e["train_loss"], e["val_loss"]) for e in straight.curve]
    assert sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir() if p.name.startswith("best_")) == [
        straight.best_checkpoint.name]


def test_validation_leaves_the_training_stream_unchanged(tmp_path):
    """Guarantee: the held-out evaluations draw from their own fixed RNG and restore the
    training RNG, so a run that validates has, at every step, the weights of a run that
    never validates (bit for bit on CPU), and every evaluation of the same weights draws
    the same flow times and noise."""

    def flow_dit(seed=0):
        torch.manual_seed(seed)
        return make_policy("flow_dit", chunk_size=H, n_action_steps=2, action_dim=A, state_dim=S, image_size=IMG,
                           vision_width=4, dim=16, n_heads=2, n_layers=2, device="cpu")

    val = Windows(n=12, seed=8)
    cfg = dict(steps=6, eval_every=1, patience=None, save_every=1, ema_decay=0.5, log_every=3)
    with_val = train(flow_dit(), Windows(), _cfg(tmp_path / "v", **cfg), val_dataset=val)
    without = train(flow_dit(), Windows(), _cfg(tmp_path / "n", **cfg))
    assert without.curve == [] and with_val.step == without.step == 6
    assert with_val.stop_reason == "max_steps" and with_val.converged is None  # patience None: no verdict
    assert len(with_val.curve) == 6
    for step in range(1, 7):
        ck = f"checkpoints/step_{step:08d}"
        assert _same(_weights(tmp_path / "v" / ck), _weights(tmp_path / "n" / ck)), step
    # every value is the by-hand held-out loss of that step's EMA weights under the documented seed
    for e in with_val.curve:
        ref = flow_dit()
        ref.load_state_dict(load_file(tmp_path / "v" / f"checkpoints/step_{e['step']:08d}" / "ema.safetensors"))
        assert _reference_val_loss(ref, val, 8, 8, 5) == pytest.approx(e["val_loss"], rel=1e-6), e
    # the held-out samples are normalised like the training ones
    norm = ScaleNormalizer()
    train(_bc(), Windows(), _cfg(None, steps=2, eval_every=1, val_batches=2), normalizer=norm, val_dataset=val)
    assert norm.calls == 2 + 2  # two training batches, the two held-out batches once


@pytest.mark.parametrize("change, field", [({"eval_every": -1}, "eval_every"), ({"val_batches": 0}, "val_batches"),
                                           ({"patience": 0}, "patience"), ({"min_delta": -0.1}, "min_delta"),
                                           ({"min_delta": 1.0}, "min_delta"), ({"val_fraction": 1.0}, "val_fraction"),
                                           ({"patience": 2.5}, "patience")])
def test_validation_settings_are_checked(change, field):
    with pytest.raises(ValueError, match=f"TrainConfig.{field}"):
        TrainConfig(**change)


def test_bad_held_out_set_is_named():
    with pytest.raises(KeyError, match="val_dataset: .*observation.images.head"):
        train(_bc(), Windows(), _cfg(steps=2, eval_every=1), val_dataset=Windows(n=4, drop=[keys.image_key("head")]))
    with pytest.raises(ValueError, match="val_dataset is empty"):
        train(_bc(), Windows(), _cfg(steps=2, eval_every=1), val_dataset=Windows(n=0))


# ---------------------------------------------------------------------------- DDP

_WORKER = textwrap.dedent(
    """
    import sys, torch
    sys.path.insert(0, {tests!r})
    from test_train import Windows, _bc, _cfg
    from wamlab.train import train
    res = train(_bc(loss="mse"), Windows(n=32), _cfg(sys.argv[1], steps=6, batch_size=4, lr=1e-2, log_every=3,
                eval_every=3), val_dataset=Windows(n=8, seed=8))
    assert res.world_size == 2 and res.step == 6 and len(res.curve) == 2
    """
)


def test_ddp_two_gloo_processes_match_one_process_with_the_global_batch(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(_WORKER.format(tests=str(__import__("pathlib").Path(__file__).parent)))
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
         str(tmp_path / "ddp")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single = train(_bc(loss="mse"), Windows(n=32), _cfg(tmp_path / "one", steps=6, batch_size=8, lr=1e-2, log_every=3,
                                                        eval_every=3), val_dataset=Windows(n=8, seed=8))
    a, b = _weights(single.checkpoint), _weights(latest_checkpoint(tmp_path / "ddp"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5), k
    assert any(not torch.equal(a[k], _weights_init()[k]) for k in a)  # it did train
    rows = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [3, 6]  # one writer (rank 0): two ranks appending would give 4 rows
    assert rows[-1]["loss"] == pytest.approx(single.metrics["loss"], rel=1e-4)  # averaged over ranks
    # the held-out curve: every rank evaluates all 8 held-out samples, rank 0's value is written
    curve = json.loads((tmp_path / "ddp" / "training_summary.json").read_text())["curve"]
    assert [e["step"] for e in curve] == [e["step"] for e in single.curve] == [3, 6]
    for e, f in zip(curve, single.curve):
        assert e["val_loss"] == pytest.approx(f["val_loss"], rel=1e-4)
        assert e["train_loss"] == pytest.approx(f["train_loss"], rel=1e-4)  # averaged over ranks
    best = f"best_{single.best_step:08d}"
    assert sorted(p.name for p in (tmp_path / "ddp" / "checkpoints").iterdir()) == sorted({best, "step_00000006"})


def _weights_init():
    return _bc(loss="mse").state_dict()


# ---------------------------------------------------------------------------- CLI and bench


def test_cli_train_without_a_dataset_module_or_folder(tmp_path, capsys, monkeypatch):
    assert cli.main(["train", "bc", "--data", str(tmp_path / "missing")]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    import builtins

    real_import = builtins.__import__

    def no_data(name, *args, **kw):
        if name.startswith("wamlab.data"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_data)
    assert cli.main(["train", "bc", "--data", str(tmp_path)]) == 2
    assert "dataset module is not available" in capsys.readouterr().err


def test_bench_train_suite_runs(monkeypatch):
    monkeypatch.setattr(train_bench, "SIZES", {"policies": ("bc", "act"), "steps": 2, "repeats": 2, "batch": 4,
                                                "samples": 8, "latency_repeats": 2})
    torch.set_num_threads(2)
    out = train_bench.bench_train(False)
    assert torch.get_num_threads() == 2 and out["threads"] == 1  # one thread while it measures, then restored
    assert set(out["policies"]) == {"bc", "act"} and out["target_overhead_x"] == 1.25
    for name, r in out["policies"].items():
        assert r["bare_steps_per_s"] > 0 and r["train_steps_per_s"] > 0 and r["overhead_x"] > 0
        assert r["overhead_x"] == min(r["train_loop_cpu_s"]) / min(r["bare_cpu_s"])  # cpu here
        assert r["overhead_wall_x"] == min(r["train_loop_s"]) / min(r["bare_s"])
        assert r["meets_target"] == (r["overhead_x"] <= 1.25) and out[f"{name}_overhead_x"] == r["overhead_x"]
        assert len(r["bare_s"]) == len(r["train_loop_s"]) == 2 and r["steps_per_repeat"] == 2
    assert out["meets_target"] == all(r["meets_target"] for r in out["policies"].values())
    assert out["worst_overhead_x"] == max(r["overhead_x"] for r in out["policies"].values())
    assert out["policies"]["bc"]["sample_shapes"]["observation.images.head"] == [3, 64, 64]
    assert out["predict_chunk_ms_min"] <= out["predict_chunk_ms_mean"] <= out["predict_chunk_ms_max"]
    with pytest.raises(ValueError, match="unknown policies"):
        monkeypatch.setattr(train_bench, "SIZES", {**train_bench.SIZES, "policies": ("nope",)})
        train_bench.bench_train(False)
