"""The shipped samples in data_samples/ (``make samples``) are there, valid and as specified."""

from __future__ import annotations

import pytest

from wamlab import keys
from wamlab.data import WamDataset, WindowDataset
from wamlab.data.collect import NEXT_SUCCESS, dataset_size, read_collection
from wamlab.data.samples import SAMPLES, sample_config, sample_path, samples_dir


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_sample_is_shipped_valid_and_as_specified(name):
    root = sample_path(name)  # raises (no skip) when missing
    ds = WamDataset(root).check()
    meta = read_collection(root)
    cfg = sample_config(name)
    assert meta["settings"] == cfg.identity()
    assert ds.num_episodes == cfg.episodes == meta["summary"]["episodes"]
    assert meta["summary"]["successes"] == cfg.episodes  # only successful episodes are shipped
    for i in range(ds.num_episodes):
        success = ds.episode(i, [NEXT_SUCCESS])[NEXT_SUCCESS]
        assert success[-1] and not success[:-1].any()
    w = WindowDataset(ds, context=2, horizon=8)
    s = w[len(w) // 2]
    assert bool(s[keys.MASK_ACTION]) == (cfg.embodiment == "robot")
    assert s[keys.MASK_VIDEO] and s[keys.MASK_MOTION] and s[keys.EMBODIMENT] == cfg.embodiment
    assert (keys.OBS_TRACKS in ds.features) == cfg.tracks
    assert (keys.depth_key("head") in ds.features) == cfg.depth
    if cfg.tracks:
        vis = ds.episode(0, [keys.OBS_TRACKS_VISIBLE])[keys.OBS_TRACKS_VISIBLE]
        assert vis.mean() > 0.5


def test_samples_stay_small():
    assert dataset_size(samples_dir()) < 8e6
    assert all((samples_dir() / n / "meta/info.json").is_file() for n in SAMPLES)
