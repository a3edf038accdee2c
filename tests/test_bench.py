import json

import pytest

from wamlab import bench, train_bench


def test_nn_bench_prints_and_saves_json(tmp_path, capsys, monkeypatch):
    calls = []
    real = bench.timeit

    def few(fn, *, repeats, warmup=2):
        calls.append(repeats)
        return real(fn, repeats=1, warmup=0)

    monkeypatch.setattr(bench, "timeit", few)
    assert bench.run("nn", out_dir=tmp_path, quick=True) == 0
    record = json.loads((tmp_path / "nn.json").read_text())
    res = record["results"]
    assert res["transformer_4x128_train_steps_per_s"] > 0
    assert res["attention_probs_overhead_x"] > 0
    assert record["environment"]["torch"].startswith("2.")
    assert "attention_sdpa_ms" in capsys.readouterr().out


def test_timeit_reports_min_mean_max():
    t = bench.timeit(lambda: sum(range(1000)), repeats=5, warmup=0)
    assert t["min_s"] <= t["mean_s"] <= t["max_s"]


@pytest.mark.parametrize("name", train_bench.POLICIES)
def test_bench_train_samples_are_training_batches_of_each_policy(name):
    """The synthetic samples of ``bench train`` hold every key the policy trains on, at its
    shapes: they pass the policy's own batch check and train one step."""
    import torch

    from wamlab import keys
    from wamlab.policy import make_policy

    torch.manual_seed(0)
    extra = {"vision": "conv"} if name == "rise" else {}  # the frozen-encoder variant needs a trained encoder
    policy = make_policy(name, preset="cpu", device="cpu", **extra)
    spec = train_bench.sample_spec(policy)
    data = train_bench.SyntheticDataset(spec, 3, seed=1)
    assert len(data) == 3 and set(data[2]) == set(spec)
    batch = torch.utils.data.default_collate([data[0], data[1]])
    for k, f in spec.items():
        if f.kind != "text":
            assert tuple(batch[k].shape) == (2, *f.shape), k
    if name not in ("being", "flomo"):  # the others' windows carry the observation keys themselves
        assert set(policy.input_keys()) | set(policy.target_keys()) <= set(spec)
        frames = policy.observation_history()[0]
        for k in policy.input_keys():
            if k != keys.TASK:  # [frames, ...] when the model reads a history
                assert (spec[k].shape[0] == frames) == (frames > 1), k
    policy.check_batch(batch, training=True)
    if callable(getattr(policy, "prepare", None)):  # what train() does first (BeT's bins, RISE's energy stats)
        policy.prepare(data)
    loss, metrics = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and "loss" in metrics
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert keys.ACTION in spec and batch[keys.pad_key(keys.ACTION)].dtype == torch.bool
    # and through the training loop, with a held-out evaluation (eval mode, no grad) at each step
    from wamlab.train import TrainConfig, train

    res = train(policy, data, TrainConfig(steps=2, batch_size=2, eval_every=1, progress=False, device="cpu"),
                val_dataset=train_bench.SyntheticDataset(spec, 3, seed=2))
    assert [e["step"] for e in res.curve] == [1, 2] and all(torch.isfinite(torch.tensor(e["val_loss"]))
                                                            for e in res.curve)
