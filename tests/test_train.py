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
from wamlab.io import load_checkpoint
from wamlab.policy import Policy, PolicyConfig, make_policy, register_policy
from wamlab.train import (
    EMA,
    EpochSampler,
    TrainConfig,
    latest_checkpoint,
    load_policy,
    lr_factor,
    parse_overrides,
    train,
)

H, A, S, IMG = 4, 3, 5, 16


@pytest.fixture(autouse=True)
def _one_thread():
    """Intra-op threads = 1: on the shared 2-core machine a busy second core makes every
    OpenMP region wait for it (tiny models ran ~70x slower with 2 threads under load)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


class Windows(torch.utils.data.Dataset):
    """Synthetic WindowDataset-like samples; the action chunk is a function of the state."""

    def __init__(self, n=44, drop=(), crash_after=None):
        g = torch.Generator().manual_seed(7)
        self.state = torch.randn(n, S, generator=g)
        self.img = torch.rand(n, 3, IMG, IMG, generator=g)
        mix = torch.randn(S, H * A, generator=g)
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


# ---------------------------------------------------------------------------- DDP

_WORKER = textwrap.dedent(
    """
    import sys, torch
    sys.path.insert(0, {tests!r})
    from test_train import Windows, _bc, _cfg
    from wamlab.train import train
    res = train(_bc(loss="mse"), Windows(n=32), _cfg(sys.argv[1], steps=6, batch_size=4, lr=1e-2, log_every=3))
    assert res.world_size == 2 and res.step == 6
    """
)


def test_ddp_two_gloo_processes_match_one_process_with_the_global_batch(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(_WORKER.format(tests=str(__import__("pathlib").Path(__file__).parent)))
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
         str(tmp_path / "ddp")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single = train(_bc(loss="mse"), Windows(n=32), _cfg(tmp_path / "one", steps=6, batch_size=8, lr=1e-2, log_every=3))
    a, b = _weights(single.checkpoint), _weights(latest_checkpoint(tmp_path / "ddp"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5), k
    assert any(not torch.equal(a[k], _weights_init()[k]) for k in a)  # it did train
    rows = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [3, 6]  # one writer (rank 0): two ranks appending would give 4 rows
    assert rows[-1]["loss"] == pytest.approx(single.metrics["loss"], rel=1e-4)  # averaged over ranks
    assert [p.name for p in (tmp_path / "ddp" / "checkpoints").iterdir()] == ["step_00000006"]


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
    monkeypatch.setattr(train_bench, "SIZES", {"steps": 3, "repeats": 1, "batch": 4, "image": 16, "samples": 16,
                                                "latency_repeats": 2})
    out = train_bench.bench_train(False)
    assert out["overhead_x"] > 0 and out["bare_samples_per_s"] > 0
    assert out["predict_chunk_ms_min"] <= out["predict_chunk_ms_mean"] <= out["predict_chunk_ms_max"]
