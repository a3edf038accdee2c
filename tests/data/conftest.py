"""Shared helpers for the wamlab.data tests: small synthetic datasets."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from wamlab import keys
from wamlab.data import DatasetWriter, FeatureSpec, wamlab_features

HW = (8, 10)


def all_features() -> dict[str, FeatureSpec]:
    """Every feature type: RGB, depth, poses, vectors, tracks, bool, int, strings, float64."""
    feats = wamlab_features(state_dim=5, action_dim=4, cameras=("head", "wrist_left"), image_hw=HW,
                            depth_cameras=("head",), pose_cameras=("head",), n_tracks=6,
                            env_state_dim=7)
    feats["observation.extra64"] = FeatureSpec("float64", (2,))
    feats["observation.scalar"] = FeatureSpec.scalar("float32")
    return feats


def make_episode(feats: dict[str, FeatureSpec], length: int, seed: int, *,
                 embodiment: str = "robot", available: bool = True) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out: dict[str, object] = {}
    for k, s in feats.items():
        shape = (length, *s.shape) if not s.is_scalar else (length,)
        if k == keys.EMBODIMENT:
            out[k] = embodiment
        elif k == keys.SUBTASK:
            out[k] = [f"sub {i // 3}" for i in range(length)]
        elif s.is_string:
            out[k] = [f"s{seed}-{i}" for i in range(length)]
        elif s.is_depth:
            out[k] = rng.integers(0, 65535, shape).astype(np.uint16)
        elif s.is_image:
            out[k] = rng.integers(0, 256, shape).astype(np.uint8)
        elif k == keys.ACTION_AVAILABLE:
            out[k] = np.full(length, available)
        elif s.dtype == "bool":
            out[k] = rng.random(shape) > 0.5
        elif s.dtype == "int64":
            out[k] = np.arange(length, dtype=np.int64) // 3
        elif k == keys.ACTION:
            # frame-identifying values: action[i] = seed*1000 + i (+ dim/10)
            out[k] = (seed * 1000 + np.arange(length)[:, None] + np.arange(s.shape[0]) / 10
                      ).astype(s.dtype)
        else:
            out[k] = rng.standard_normal(shape).astype(s.dtype)
    return out


def write_dataset(root: Path, lengths=(5, 7, 3), *, feats=None, fps=10, tasks=None, **kw):
    feats = feats or all_features()
    w = DatasetWriter(root, fps, feats, **kw)
    episodes = []
    for i, n in enumerate(lengths):
        ep = make_episode(feats, n, seed=i)
        task = tasks[i] if tasks else f"task {i % 2}"
        w.add_episode(ep, task)
        episodes.append(ep)
    w.finalize()
    return w, episodes


def tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (hidden ones too)."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def base_dataset(tmp_path_factory) -> tuple[Path, list[dict]]:
    """A finalized dataset with every feature type (read-only: copy it before changing)."""
    root = tmp_path_factory.mktemp("base") / "ds"
    _, episodes = write_dataset(root)
    return root, episodes


@pytest.fixture
def dataset_copy(base_dataset, tmp_path) -> tuple[Path, list[dict]]:
    root, episodes = base_dataset
    dst = tmp_path / "ds"
    shutil.copytree(root, dst)
    return dst, episodes


def write_foreign(root: Path, *, lengths=(4, 6), hw=(6, 5), fps=15, video=False) -> list[dict]:
    """A LeRobot v3 dataset written with plain pyarrow/pandas (no wamlab, no extras)."""
    import io

    from PIL import Image

    rng = np.random.default_rng(7)
    h, w = hw
    rows = []
    eps = []
    start = 0
    for e, n in enumerate(lengths):
        state = rng.standard_normal((n, 3)).astype(np.float32)
        action = rng.standard_normal((n, 2)).astype(np.float32)
        imgs = rng.integers(0, 256, (n, h, w, 3)).astype(np.uint8)
        eps.append({"observation.state": state, "action": action, "observation.images.top": imgs})
        for i in range(n):
            buf = io.BytesIO()
            Image.fromarray(imgs[i]).save(buf, format="PNG")
            rows.append({
                "observation.state": state[i].tolist(),
                "action": action[i].tolist(),
                "observation.images.top": {"bytes": buf.getvalue(), "path": None},
                "timestamp": np.float32(i / fps),
                "frame_index": i, "episode_index": e, "index": start + i, "task_index": e % 2,
            })
        start += n
    table = pa.Table.from_pylist(rows, schema=pa.schema([
        ("observation.state", pa.list_(pa.float32())),
        ("action", pa.list_(pa.float32())),
        ("observation.images.top", pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
        ("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
        ("index", pa.int64()), ("task_index", pa.int64())]))
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    ends = np.cumsum(lengths)
    pq.write_table(pa.table({
        "episode_index": list(range(len(lengths))),
        "tasks": [["push the block"] if e % 2 == 0 else ["open the door"] for e in range(len(lengths))],
        "length": list(lengths),
        "data/chunk_index": [0] * len(lengths), "data/file_index": [0] * len(lengths),
        "dataset_from_index": [int(x) for x in ends - np.asarray(lengths)],
        "dataset_to_index": [int(x) for x in ends],
    }), root / "meta/episodes/chunk-000/file-000.parquet")
    pd.DataFrame({"task_index": [0, 1]},
                 index=pd.Index(["push the block", "open the door"], name="task")
                 ).to_parquet(root / "meta/tasks.parquet")
    features = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "observation.images.top": {"dtype": "image", "shape": [h, w, 3],
                                   "names": ["height", "width", "channel"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if video:
        features["observation.images.side"] = {"dtype": "video", "shape": [3, h, w],
                                               "names": ["c", "h", "w"]}
    info = {
        "codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)), "total_tasks": 2, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    return eps
