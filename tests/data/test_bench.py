"""``wamlab bench data`` runs (quick) and reports loader and model numbers."""

from __future__ import annotations

import json

from wamlab import bench


def test_data_bench_quick(tmp_path):
    assert bench.run("data", out_dir=tmp_path, quick=True) == 0
    res = json.loads((tmp_path / "data.json").read_text())["results"]
    for k in ("writer_frames_per_s", "loader_w0_samples_per_s", "loader_w2_samples_per_s",
              "loader_w0_cold_samples_per_s", "model_step_ms", "loader_keeps_model_fed"):
        assert res[k] > 0, k
