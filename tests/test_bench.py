import json

from wamlab import bench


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
