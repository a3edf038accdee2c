"""WamDataset: validation errors name file/episode/feature, nothing is modified; key_map."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from wamlab import keys
from wamlab.data import (
    DatasetFileError,
    DatasetFileNotFoundError,
    EpisodeIndexError,
    FeatureError,
    InfoError,
    NonFiniteError,
    TimestampError,
    UnsafePathError,
    UnsupportedFeatureError,
    WamDataset,
)

from .conftest import tree_digest, write_foreign

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def _edit_info(root: Path, **changes) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    info.update(changes)
    (root / "meta/info.json").write_text(json.dumps(info))


def _rewrite_data(root: Path, fn) -> None:
    path = root / DATA
    table = pq.read_table(path)
    pq.write_table(fn(table), path, row_group_size=table.num_rows)


def _replace_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.column_names.index(name)
    return table.set_column(i, name, pa.array(values, type=table.schema.field(name).type))


def _expect(root: Path, exc, *, load=lambda ds: ds.check(), **where):
    """Opening (and ``load``) raises ``exc`` naming ``where``; files are unchanged."""
    before = tree_digest(root)
    with pytest.raises(exc) as e:
        load(WamDataset(root))
    for attr, want in where.items():
        got = getattr(e.value, attr)
        if attr == "file":
            assert got is not None and Path(got).as_posix().endswith(want), (got, want)
        else:
            assert got == want, (attr, got, want)
    assert tree_digest(root) == before
    return e.value


def test_accessors(base_dataset):
    root, episodes = base_dataset
    ds = WamDataset(root)
    assert ds.episode_range(1) == range(5, 12)
    assert ds.episode_of(12) == 2 and list(ds.episode_of(np.array([0, 4, 5]))) == [0, 0, 1]
    f = ds.frames([13, 0, 6], [keys.ACTION, keys.TASK, "observation.images.head"])
    np.testing.assert_array_equal(f[keys.ACTION][0], episodes[2][keys.ACTION][1])
    np.testing.assert_array_equal(f["observation.images.head"][2], episodes[1]["observation.images.head"][1])
    assert list(f[keys.TASK]) == ["task 0", "task 0", "task 1"]
    assert ds[5][keys.FRAME_INDEX] == 0
    assert ds.stats[keys.ACTION]["q50"].shape == (4,)
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone.episode(2)[keys.ACTION], episodes[2][keys.ACTION])


def test_missing_data_file(dataset_copy):
    root, _ = dataset_copy
    (root / DATA).unlink()
    e = _expect(root, DatasetFileNotFoundError, file=DATA, episode=0)
    assert isinstance(e, FileNotFoundError)


def test_truncated_data_file(dataset_copy):
    root, _ = dataset_copy
    data = (root / DATA).read_bytes()
    (root / DATA).write_bytes(data[: len(data) // 2])
    _expect(root, DatasetFileError, file=DATA, episode=0)


def test_truncated_metadata(dataset_copy):
    root, _ = dataset_copy
    p = root / EPISODES
    p.write_bytes(p.read_bytes()[:100])
    _expect(root, DatasetFileError, file=EPISODES)
    (root / "meta/info.json").write_text("{not json")
    _expect(root, DatasetFileError, file="meta/info.json")


def test_missing_info(tmp_path):
    (tmp_path / "x").mkdir()
    _expect(tmp_path / "x", DatasetFileNotFoundError, file="meta/info.json")


def test_shape_disagrees_with_info(dataset_copy):
    root, _ = dataset_copy
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.state"]["shape"] = [6]
    (root / "meta/info.json").write_text(json.dumps(info))
    _expect(root, FeatureError, file=DATA, episode=0, feature="observation.state", frame=0)


def test_image_shape_disagrees_with_info(dataset_copy):
    root, _ = dataset_copy
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.images.head"]["shape"] = [8, 11, 3]
    (root / "meta/info.json").write_text(json.dumps(info))
    _expect(root, FeatureError, file=DATA, episode=0, feature="observation.images.head", frame=0)


def test_nan_in_actions(dataset_copy):
    root, _ = dataset_copy

    def poison(t):
        a = np.stack(t.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
        a[7, 2] = np.nan  # episode 1, frame 2
        return _replace_column(t, "action", a.tolist())

    _rewrite_data(root, poison)
    ds = WamDataset(root)
    ds.episode(0)  # other episodes still load
    _expect(root, NonFiniteError, file=DATA, episode=1, feature="action", frame=2)


def test_episode_index_gap(dataset_copy):
    root, _ = dataset_copy
    t = pq.read_table(root / EPISODES)
    pq.write_table(_replace_column(t, "episode_index", [0, 2, 3]), root / EPISODES)
    _expect(root, EpisodeIndexError, file=EPISODES, episode=1, load=lambda ds: None)


def test_non_contiguous_index_in_metadata(dataset_copy):
    root, _ = dataset_copy
    t = pq.read_table(root / EPISODES)
    t = _replace_column(t, "dataset_from_index", [0, 6, 13])
    t = _replace_column(t, "dataset_to_index", [5, 13, 16])
    pq.write_table(t, root / EPISODES)
    _expect(root, EpisodeIndexError, file=EPISODES, episode=1, load=lambda ds: None)


def test_non_contiguous_index_in_data(dataset_copy):
    root, _ = dataset_copy
    idx = list(range(15))
    idx[9] = 42
    _rewrite_data(root, lambda t: _replace_column(t, "index", idx))
    _expect(root, EpisodeIndexError, file=DATA, episode=1, feature="index", frame=4)


def test_timestamps_disagree_with_fps(dataset_copy):
    root, _ = dataset_copy
    ts = pq.read_table(root / DATA).column("timestamp").to_numpy().copy()
    ts[13] += 0.01
    _rewrite_data(root, lambda t: _replace_column(t, "timestamp", ts))
    _expect(root, TimestampError, file=DATA, episode=2, feature="timestamp", frame=1)
    _rewrite_data(root, lambda t: _replace_column(t, "timestamp", ts - ts + np.float32(0)))
    _expect(root, TimestampError, file=DATA, episode=0, feature="timestamp", frame=1)


def test_totals_and_version_checked(dataset_copy):
    root, _ = dataset_copy
    _edit_info(root, total_frames=16)
    _expect(root, InfoError, file="meta/info.json", load=lambda ds: None)
    _edit_info(root, total_frames=15, codebase_version="v2.1")
    _expect(root, InfoError, file="meta/info.json", load=lambda ds: None)
    _edit_info(root, codebase_version="v3.0", fps=0)
    _expect(root, InfoError, load=lambda ds: None)


@pytest.mark.parametrize("template", [
    "../outside/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "/etc/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
    "data/../../x/{chunk_index}/{file_index}.parquet",
    "data/{chunk_index.__class__}/{file_index}.parquet",
    "data/{episode_index}.parquet",
])
def test_path_templates_must_stay_inside_root(dataset_copy, template):
    root, _ = dataset_copy
    _edit_info(root, data_path=template)
    _expect(root, (UnsafePathError, InfoError), file="meta/info.json", load=lambda ds: None)


def test_symlink_escaping_root_is_refused(dataset_copy, tmp_path):
    root, _ = dataset_copy
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (root / DATA).rename(outside / "file-000.parquet")
    os.symlink(outside / "file-000.parquet", root / DATA)
    _expect(root, UnsafePathError, file=DATA)


def test_missing_column(dataset_copy):
    root, _ = dataset_copy
    _rewrite_data(root, lambda t: t.drop_columns(["observation.motion"]))
    ds = WamDataset(root)
    ds.episode(0, [keys.ACTION])
    _expect(root, FeatureError, file=DATA, episode=0, feature="observation.motion")


def test_rows_out_of_place(dataset_copy):
    root, _ = dataset_copy
    epi = [0] * 5 + [1] * 6 + [2] * 4
    _rewrite_data(root, lambda t: _replace_column(t, "episode_index", epi))
    _expect(root, EpisodeIndexError, file=DATA, episode=1, frame=6)


def test_foreign_dataset_with_key_map(tmp_path):
    root = tmp_path / "foreign"
    eps = write_foreign(root)
    ds = WamDataset(root, key_map={"observation.images.top": "observation.images.head"})
    assert "observation.images.head" in ds.features and "observation.images.top" not in ds.features
    assert ds.stats == {} and ds.tasks == ["push the block", "open the door"] and ds.fps == 15
    ds.check()
    for i, ep in enumerate(eps):
        got = ds.episode(i)
        np.testing.assert_array_equal(got["observation.images.head"], ep["observation.images.top"])
        np.testing.assert_array_equal(got["observation.state"], ep["observation.state"])
        assert got[keys.TASK][0] == ds.tasks[i % 2]
    with pytest.raises(InfoError, match="key_map") as e:
        WamDataset(root, key_map={"observation.images.nope": "observation.images.head"})
    assert e.value.feature == "observation.images.nope"
    with pytest.raises(InfoError, match="collide"):
        WamDataset(root, key_map={"observation.images.top": "action"})


def test_foreign_video_feature_gives_clear_error(tmp_path):
    root = tmp_path / "foreign"
    write_foreign(root, video=True)
    ds = WamDataset(root)
    ds.episode(0, ["observation.state", keys.ACTION])  # the rest still loads
    with pytest.raises(UnsupportedFeatureError, match="video") as e:
        ds.episode(0)
    assert e.value.feature == "observation.images.side"
    assert "videos/observation.images.side" in e.value.file
    ds.check()  # skips video features
