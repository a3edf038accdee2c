"""DatasetWriter: round trip, v3 layout, staging atomicity, resume, determinism."""

from __future__ import annotations

import io
import json
import string

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image

from wamlab import keys
from wamlab.data import (
    DatasetWriter,
    EpisodeIndexError,
    FeatureError,
    FeatureSpec,
    NonFiniteError,
    StagingError,
    UnsupportedFeatureError,
    WamDataset,
)
from wamlab.data import writer as writer_mod

from .conftest import all_features, make_episode, tree_digest


def test_round_trip_every_feature_type_exact(base_dataset):
    root, episodes = base_dataset
    ds = WamDataset(root)
    feats = all_features()
    assert ds.num_episodes == 3 and ds.num_frames == 15 and ds.fps == 10
    for i, ep in enumerate(episodes):
        got = ds.episode(i)
        for k, spec in feats.items():
            want = ep[k]
            if spec.is_string:
                want = [want] * len(got[k]) if isinstance(want, str) else want
                assert list(got[k]) == list(want), k
            else:
                assert got[k].dtype == np.asarray(want).dtype, k
                np.testing.assert_array_equal(got[k], want, err_msg=k)
        assert list(got[keys.TASK]) == [f"task {i % 2}"] * len(got[keys.TASK])
    assert ds.tasks == ["task 0", "task 1"]


def test_images_are_byte_exact_png(base_dataset):
    root, episodes = base_dataset
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    blob = table.column("observation.images.head")[0].as_py()
    assert blob["path"] is None
    img = np.asarray(Image.open(io.BytesIO(blob["bytes"])))
    np.testing.assert_array_equal(img, episodes[0]["observation.images.head"][0])
    depth = np.asarray(Image.open(io.BytesIO(table.column("observation.depth.head")[0].as_py()["bytes"])))
    assert depth.dtype == np.uint16
    np.testing.assert_array_equal(depth, episodes[0]["observation.depth.head"][0])


def test_info_json_layout_and_templates_resolve(base_dataset):
    root, _ = base_dataset
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["robot_type"] == "unitree_g1"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 15, 2)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert "{video_key}" in info["video_path"]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][k]["shape"] == [1]
    assert info["features"]["observation.images.head"] == {
        "dtype": "image", "shape": [8, 10, 3], "names": ["height", "width", "channel"]}
    assert info["features"]["observation.depth.head"]["info"]["depth_unit"] == "mm"
    eps = pd.read_parquet(root / "meta/episodes/chunk-000/file-000.parquet")
    for _, row in eps.iterrows():
        path = root / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                               file_index=row["data/file_index"])
        assert path.is_file()
    fields = {f for _, f, _, _ in string.Formatter().parse(info["data_path"]) if f}
    assert fields == {"chunk_index", "file_index"}


def test_plain_pandas_reads_everything(base_dataset):
    root, episodes = base_dataset
    data = pd.read_parquet(root / "data/chunk-000/file-000.parquet")
    assert list(data["index"]) == list(range(15))
    assert list(data["episode_index"]) == [0] * 5 + [1] * 7 + [2] * 3
    fi = np.concatenate([np.arange(n) for n in (5, 7, 3)])
    assert list(data["frame_index"]) == list(fi)
    np.testing.assert_array_equal(data["timestamp"].to_numpy(), (fi / 10).astype(np.float32))
    np.testing.assert_array_equal(np.stack(data["action"].to_numpy()[:5]), episodes[0]["action"])
    tasks = pd.read_parquet(root / "meta/tasks.parquet")
    assert tasks.index.name == "task"
    assert tasks.loc["task 1"].task_index == 1
    eps = pd.read_parquet(root / "meta/episodes/chunk-000/file-000.parquet")
    assert list(eps["length"]) == [5, 7, 3]
    assert list(eps["dataset_from_index"]) == [0, 5, 12]
    assert list(eps["dataset_to_index"]) == [5, 12, 15]
    assert [list(t) for t in eps["tasks"]] == [["task 0"], ["task 1"], ["task 0"]]
    assert "stats/action/mean" in eps.columns and "stats/observation.images.head/q99" in eps.columns
    np.testing.assert_allclose(np.stack(eps["stats/action/mean"][1]),
                               episodes[1]["action"].mean(0), rtol=1e-6)
    stats = json.loads((root / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count",
                                    "q01", "q10", "q50", "q90", "q99"}


def test_data_files_roll_over_by_size_and_chunk(tmp_path):
    feats = {"observation.images.head": FeatureSpec.image(16, 16), "action": FeatureSpec.vector(3)}
    w = DatasetWriter(tmp_path / "ds", 10, feats, chunks_size=2, data_file_size_mb=0.004)
    rng = np.random.default_rng(0)
    for i in range(5):
        w.add_episode({"observation.images.head": rng.integers(0, 256, (6, 16, 16, 3), dtype=np.uint8),
                       "action": np.full((6, 3), i, np.float32)}, "t")
    w.finalize()
    files = sorted(p.relative_to(tmp_path / "ds").as_posix() for p in (tmp_path / "ds/data").rglob("*.parquet"))
    assert len(files) >= 3 and "data/chunk-001/file-000.parquet" in files
    ds = WamDataset(tmp_path / "ds")
    for i in range(5):
        np.testing.assert_array_equal(ds.episode(i, ["action"])["action"], np.full((6, 3), i))
    assert list(ds.frames(range(30), [keys.INDEX])[keys.INDEX]) == list(range(30))


def test_bad_input_raises_before_writing_anything(tmp_path):
    feats = all_features()
    w = DatasetWriter(tmp_path / "ds", 10, feats)
    w.add_episode(make_episode(feats, 4, 0), "t")
    before = tree_digest(tmp_path / "ds")

    ep = make_episode(feats, 4, 1)
    ep[keys.ACTION] = ep[keys.ACTION].copy()
    ep[keys.ACTION][2, 1] = np.nan
    with pytest.raises(NonFiniteError) as e:
        w.add_episode(ep, "t")
    assert (e.value.episode, e.value.feature, e.value.frame) == (1, "action", 2)
    assert "episode 1" in str(e.value) and "'action'" in str(e.value) and "frame 2" in str(e.value)

    bad = make_episode(feats, 4, 1)
    bad[keys.OBS_STATE] = bad[keys.OBS_STATE][:, :4]
    with pytest.raises(FeatureError, match="observation.state"):
        w.add_episode(bad, "t")
    bad = make_episode(feats, 4, 1)
    bad["observation.images.head"] = bad["observation.images.head"].astype(np.float32)
    with pytest.raises(FeatureError, match="uint8"):
        w.add_episode(bad, "t")
    bad = make_episode(feats, 4, 1)
    bad[keys.OBS_MOTION] = bad[keys.OBS_MOTION][:3]
    with pytest.raises(FeatureError, match="3 frames, expected 4"):
        w.add_episode(bad, "t")
    bad = make_episode(feats, 4, 1)
    del bad[keys.OBS_TRACKS]
    with pytest.raises(FeatureError, match="missing"):
        w.add_episode(bad, "t")
    bad = make_episode(feats, 4, 1)
    bad["timestamp"] = np.zeros(4)
    with pytest.raises(FeatureError, match="standard column"):
        w.add_episode(bad, "t")
    bad = make_episode(feats, 4, 1)
    bad[keys.SUBTASK_INDEX] = np.zeros(4, np.float32)
    with pytest.raises(FeatureError, match="integers"):
        w.add_episode(bad, "t")
    with pytest.raises(FeatureError, match="task"):
        w.add_episode(make_episode(feats, 4, 1), ["t"] * 3)
    with pytest.raises(StagingError, match="already staged"):
        w.add_episode(make_episode(feats, 4, 1), "t", episode_index=0)
    assert tree_digest(tmp_path / "ds") == before
    assert w.completed_episodes() == {0}


def test_exception_mid_episode_leaves_no_partial_episode(tmp_path, monkeypatch):
    feats = all_features()
    w = DatasetWriter(tmp_path / "ds", 10, feats)
    w.add_episode(make_episode(feats, 4, 0), "t")
    before = tree_digest(tmp_path / "ds")

    # crash while encoding images (after validation): nothing written
    calls = {"n": 0}
    real = writer_mod.to_arrow

    def flaky(values, spec):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("killed")
        return real(values, spec)

    monkeypatch.setattr(writer_mod, "to_arrow", flaky)
    with pytest.raises(RuntimeError):
        w.add_episode(make_episode(feats, 4, 1), "t")
    monkeypatch.undo()
    assert tree_digest(tmp_path / "ds") == before

    # crash after the parquet, before the json commit marker: the episode is not staged
    real_save = writer_mod.save_json

    def crash(path, obj, **kw):
        if str(path).endswith("episode_000001.json"):
            raise KeyboardInterrupt
        return real_save(path, obj, **kw)

    monkeypatch.setattr(writer_mod, "save_json", crash)
    with pytest.raises(KeyboardInterrupt):
        w.add_episode(make_episode(feats, 4, 1), "t")
    monkeypatch.undo()
    assert w.completed_episodes() == {0}
    assert not list((tmp_path / "ds/.staging").glob(".*tmp"))  # no temp files left
    # a resumed writer redoes episode 1 and finalizes both
    w2 = DatasetWriter(tmp_path / "ds", 10, feats)
    assert w2.add_episode(make_episode(feats, 4, 1), "t") == 1
    w2.finalize()
    assert WamDataset(tmp_path / "ds").num_episodes == 2


def test_finalize_failure_keeps_previous_dataset(tmp_path, monkeypatch):
    feats = all_features()
    w = DatasetWriter(tmp_path / "ds", 10, feats)
    w.add_episode(make_episode(feats, 4, 0), "t")
    w.finalize()
    before = {k: v for k, v in tree_digest(tmp_path / "ds").items() if not k.startswith(".staging")}
    w.add_episode(make_episode(feats, 3, 1), "t")

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(writer_mod, "_parquet_write", boom)
    with pytest.raises(RuntimeError):
        w.finalize()
    after = {k: v for k, v in tree_digest(tmp_path / "ds").items() if not k.startswith(".staging")}
    assert after == before
    assert WamDataset(tmp_path / "ds").num_episodes == 1


def test_refinalize_equals_single_finalize_and_is_deterministic(tmp_path):
    feats = all_features()
    a = DatasetWriter(tmp_path / "a", 10, feats)
    for i in range(3):
        a.add_episode(make_episode(feats, 3 + i, i), f"task {i}")
    a.finalize()
    for i in range(3, 5):
        a.add_episode(make_episode(feats, 3 + i, i), f"task {i % 2}")
    a.finalize()
    a.finalize()
    b = DatasetWriter(tmp_path / "b", 10, feats)
    for i in range(5):
        b.add_episode(make_episode(feats, 3 + i, i), f"task {i}" if i < 3 else f"task {i % 2}")
    b.finalize()
    da = {k: v for k, v in tree_digest(tmp_path / "a").items()}
    db = {k: v for k, v in tree_digest(tmp_path / "b").items()}
    assert da == db
    assert not any(k.startswith((".build", ".old")) for k in da)


def test_resume_and_config_checks(tmp_path):
    feats = all_features()
    w = DatasetWriter(tmp_path / "ds", 10, feats)
    w.add_episode(make_episode(feats, 3, 0), "t")
    w.add_episode(make_episode(feats, 3, 2), "t", episode_index=2)
    assert DatasetWriter(tmp_path / "ds", 10, feats).completed_episodes() == {0, 2}
    with pytest.raises(EpisodeIndexError, match="missing") as e:
        w.finalize()
    assert e.value.episode == 1
    assert not (tmp_path / "ds/meta").exists()
    with pytest.raises(StagingError, match="fps"):
        DatasetWriter(tmp_path / "ds", 20, feats)
    other = dict(feats)
    other["observation.more"] = FeatureSpec.vector(2)
    with pytest.raises(StagingError, match="features"):
        DatasetWriter(tmp_path / "ds", 10, other)
    w.add_episode(make_episode(feats, 3, 1), "t", episode_index=1)
    w.add_episode(make_episode(feats, 4, 5), "t", episode_index=1, overwrite=True)
    w.finalize()
    assert WamDataset(tmp_path / "ds").episode_lengths.tolist() == [3, 4, 3]


def test_refuses_to_replace_foreign_dataset_and_video(tmp_path):
    from .conftest import write_foreign

    write_foreign(tmp_path / "foreign")
    with pytest.raises(StagingError, match="refusing"):
        DatasetWriter(tmp_path / "foreign", 10, {"action": FeatureSpec.vector(2)})
    with pytest.raises(UnsupportedFeatureError, match="video") as e:
        DatasetWriter(tmp_path / "v", 10, {"observation.images.head": FeatureSpec("video", (8, 8, 3))})
    assert e.value.feature == "observation.images.head"
    assert not (tmp_path / "v").exists()
    with pytest.raises(FeatureError):
        DatasetWriter(tmp_path / "x", 10, {"timestamp": FeatureSpec.scalar()})


def test_depth_float_metres_and_allow_nan(tmp_path):
    feats = {"observation.depth.head": FeatureSpec.depth(4, 4),
             "observation.tracks": FeatureSpec("float32", (3, 3), info={"allow_nan": True}),
             "action": FeatureSpec.vector(2)}
    w = DatasetWriter(tmp_path / "ds", 5, feats)
    depth = np.linspace(0, 3.0, 2 * 16).reshape(2, 4, 4)
    tracks = np.zeros((2, 3, 3), np.float32)
    tracks[1, 0] = np.nan
    w.add_episode({"observation.depth.head": depth, "observation.tracks": tracks,
                   "action": np.zeros((2, 2))}, "t")
    w.finalize()
    ds = WamDataset(tmp_path / "ds")
    ep = ds.episode(0)
    assert ep["observation.depth.head"].dtype == np.uint16
    np.testing.assert_allclose(ep["observation.depth.head"] / 1000.0, depth, atol=0.0005 + 1e-12)
    assert np.isnan(ep["observation.tracks"][1, 0]).all()
    assert np.isfinite(ds.stats["observation.tracks"]["mean"]).all()


def test_staging_dir_is_not_part_of_the_layout(base_dataset):
    root, _ = base_dataset
    assert (root / ".staging/writer.json").is_file()
    assert sorted(p.name for p in root.iterdir() if not p.name.startswith(".")) == ["data", "meta"]
