"""Write datasets in the LeRobot v3 layout, one episode at a time, resumably.

:meth:`DatasetWriter.add_episode` validates a whole episode (every feature's shape and
dtype, NaN/inf in float features, the tasks) **before** anything is written, then
stages it::

    root/.staging/writer.json              fps, features, robot type, file sizes
    root/.staging/episode_000007.parquet   the episode's frames (atomic write)
    root/.staging/episode_000007.json      length, tasks, per-episode stats: the
                                           commit marker, written last (atomic)

An episode counts as staged (:meth:`completed_episodes`) only when its json exists and
matches its parquet, so a process killed at any moment leaves either a complete episode
or none (a stray parquet without json is ignored and overwritten on retry).

:meth:`DatasetWriter.finalize` packs all staged episodes, in episode order, into::

    root/data/chunk-000/file-000.parquet   several episodes per file, one row group per
                                           episode; a new file once the next episode would
                                           pass data_file_size_mb (file-001, ...), a new
                                           chunk after chunks_size files
    root/meta/info.json                    codebase_version "v3.0", fps, features, totals,
                                           path templates, splits
    root/meta/tasks.parquet                task_index + task (pandas index "task")
    root/meta/episodes/chunk-000/file-000.parquet
                                           one row per episode: episode_index, tasks, length,
                                           data/chunk_index, data/file_index,
                                           dataset_from_index, dataset_to_index,
                                           meta/episodes/chunk_index, meta/episodes/file_index,
                                           stats/<feature>/<stat>
    root/meta/stats.json                   dataset stats (:mod:`wamlab.data.stats`)

Finalize builds everything in ``root/.build-<random>/`` and then swaps it in: the old
``meta/`` is moved aside first and the new ``meta/`` (holding ``info.json``) moved in
last, so a reader finds either a complete dataset or none, never a mix. It always
rebuilds from the staging area (which it keeps), so finalizing again after more episodes
were staged gives exactly what one finalize of all of them gives. Every data page carries a CRC-32 checksum (parquet's
``write_page_checksum``), which the reader verifies, so a flipped bit on disk is an error
naming the file, episode and feature rather than a silently wrong value. Output bytes depend
only on the input (no timestamps, random names or dict-order effects), for a given
pyarrow/pillow version. Task indices are assigned in order of first appearance (episode
order, then frame order).
"""

from __future__ import annotations

import math
import os
import re
import secrets
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from wamlab import keys
from wamlab.data.errors import (
    DatasetError,
    DatasetFileError,
    EpisodeIndexError,
    FeatureError,
    StagingError,
    UnsupportedFeatureError,
)
from wamlab.data.features import (
    DEFAULT_FEATURES,
    RESERVED_KEYS,
    FeatureSpec,
    _spec,
    arrow_type,
    decode_image,
    from_arrow,
    image_bytes,
    to_arrow,
    validate_values,
)
from wamlab.data.stats import (
    QuantileAccumulator,
    aggregate_stats,
    feature_stats,
    image_sample_indices,
    stats_from_json,
    stats_to_json,
)
from wamlab.io import CorruptFileError, atomic_write, load_json, save_json

__all__ = ["CODEBASE_VERSION", "DATA_PATH", "EPISODES_PATH", "VIDEO_PATH", "DatasetWriter"]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
STAGING = ".staging"
_CONFIG = "writer.json"
_TASK_COL = "__task__"
_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.json$")
_KEY_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
FORMAT = 1  # staging format version


def _episode_name(i: int, ext: str) -> str:
    return f"episode_{i:06d}.{ext}"


def _check_features(features: Mapping[str, Any]) -> dict[str, FeatureSpec]:
    if not isinstance(features, Mapping) or not features:
        raise FeatureError("features must be a non-empty mapping of key -> FeatureSpec")
    out: dict[str, FeatureSpec] = {}
    for key, value in features.items():
        if not isinstance(key, str) or not _KEY_RE.match(key) or "__" in key or key.endswith("."):
            raise FeatureError("feature keys are words of [A-Za-z0-9_.-] without '__' or '/'",
                               feature=str(key))
        if key in RESERVED_KEYS:
            raise FeatureError("is a standard column the writer fills; do not declare it", feature=key)
        spec = _spec(value, key)
        if spec.is_video:
            raise UnsupportedFeatureError(
                "dtype 'video' cannot be written: no mp4 encoder is available offline; "
                "use dtype 'image' (lossless PNG in parquet)", feature=key)
        out[key] = spec
    return out


def _parquet_write(path: Path, table: pa.Table, *, row_group_size: int | None = None) -> None:
    with atomic_write(path, "wb") as f:
        pq.write_table(table, f, compression="snappy", use_dictionary=False, write_page_checksum=True,
                       row_group_size=row_group_size or max(1, table.num_rows))


class DatasetWriter:
    """Stage episodes under ``root/.staging`` and pack them into a LeRobot v3 dataset.

    Args:
        root: dataset folder (created). A folder that already holds a dataset without
            a wamlab staging area is refused (it would be replaced).
        fps: frames per second (> 0); ``timestamp = frame_index / fps``.
        features: key -> :class:`FeatureSpec` (or its JSON dict); not the standard columns.
        robot_type: stored in info.json.
        chunks_size: data files per ``chunk-XXX`` folder.
        data_file_size_mb: a data file rolls over once the next episode would pass it.

    Re-opening a root with a staging area resumes it; the configuration must match.
    Several processes may stage into one root at once if each passes its own explicit
    ``episode_index`` (each staged file is written atomically); only one may finalize.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        fps: float,
        features: Mapping[str, FeatureSpec | Mapping[str, Any]],
        robot_type: str | None = "unitree_g1",
        chunks_size: int = 1000,
        data_file_size_mb: float = 100,
    ):
        if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
            raise DatasetError(f"fps must be a positive number, got {fps!r}")
        if int(chunks_size) != chunks_size or chunks_size < 1:
            raise DatasetError(f"chunks_size must be a positive int, got {chunks_size!r}")
        if not (isinstance(data_file_size_mb, int | float) and data_file_size_mb > 0):
            raise DatasetError(f"data_file_size_mb must be positive, got {data_file_size_mb!r}")
        self.root = Path(root)
        self.fps = int(fps) if float(fps).is_integer() else float(fps)
        self.features = _check_features(features)
        self.robot_type = robot_type
        self.chunks_size = int(chunks_size)
        self.data_file_size_mb = data_file_size_mb
        self.staging = self.root / STAGING
        config = self._config()
        cfg_path = self.staging / _CONFIG
        if cfg_path.is_file():
            try:
                old = load_json(cfg_path)
            except CorruptFileError as exc:
                raise StagingError(f"unreadable staging config: {exc}", file=cfg_path) from None
            for field in config:
                if old.get(field) != config[field]:
                    raise StagingError(
                        f"staging area was started with another {field!r} "
                        f"({old.get(field)!r} != {config[field]!r}); use another root",
                        file=cfg_path)
        else:
            if (self.root / INFO_PATH).exists():
                raise StagingError(
                    "holds a dataset that was not written by this writer's staging area; "
                    "refusing to replace it", file=self.root / INFO_PATH)
            save_json(cfg_path, config)
        self._done = self.completed_episodes()

    def _config(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "fps": self.fps,
            "robot_type": self.robot_type,
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_file_size_mb,
            "features": {k: v.to_json() for k, v in self.features.items()},
        }

    # ------------------------------------------------------------------ staging

    def completed_episodes(self) -> set[int]:
        """Indices of the episodes fully staged (safe to skip when resuming); reads the disk."""
        done: set[int] = set()
        if not self.staging.is_dir():
            return done
        for p in self.staging.iterdir():
            m = _EPISODE_RE.match(p.name)
            if not m:
                continue
            i = int(m.group(1))
            if self._staged_meta(i, strict=False) is not None:
                done.add(i)
        return done

    def _staged_meta(self, i: int, strict: bool) -> dict[str, Any] | None:
        jpath = self.staging / _episode_name(i, "json")
        ppath = self.staging / _episode_name(i, "parquet")
        try:
            meta = load_json(jpath)
            ok = (isinstance(meta, dict) and meta.get("episode_index") == i and ppath.is_file()
                  and ppath.stat().st_size == meta.get("parquet_bytes"))
        except (FileNotFoundError, CorruptFileError):
            ok, meta = False, None
        if not ok:
            if strict:
                raise StagingError("staged episode is incomplete or does not match its parquet",
                                   file=jpath, episode=i)
            return None
        return meta

    def add_episode(
        self,
        frames: Mapping[str, np.ndarray | list],
        tasks: str | Sequence[str],
        episode_index: int | None = None,
        *,
        overwrite: bool = False,
    ) -> int:
        """Validate and stage one episode; returns its index.

        Args:
            frames: every declared feature -> per-frame values ``[T, *shape]`` (a single
                string is repeated for string features).
            tasks: the instruction, one for the episode or one per frame.
            episode_index: default: one past the largest index this writer knows staged
                (scanned at construction, then its own additions).
            overwrite: replace an already staged episode with this index.

        Raises:
            FeatureError / NonFiniteError naming the episode, feature and frame;
            StagingError for a duplicate index. Nothing is written when it raises.
        """
        if episode_index is None:
            episode_index = max(self._done) + 1 if self._done else 0
        if isinstance(episode_index, bool) or int(episode_index) != episode_index or episode_index < 0:
            raise StagingError(f"episode_index must be a non-negative int, got {episode_index!r}")
        ep = int(episode_index)
        if (ep in self._done or self._staged_meta(ep, strict=False) is not None) and not overwrite:
            raise StagingError("is already staged (pass overwrite=True to replace it)",
                               file=self.staging / _episode_name(ep, "json"), episode=ep)
        if not isinstance(frames, Mapping):
            raise FeatureError(f"frames must be a mapping of feature -> values, got "
                               f"{type(frames).__name__}", episode=ep)
        for key in frames:
            if key not in self.features:
                why = ("is a standard column the writer fills" if key in RESERVED_KEYS
                       else "is not a declared feature")
                raise FeatureError(why, episode=ep, feature=str(key))
        for key in self.features:
            if key not in frames:
                raise FeatureError("is missing from the episode", episode=ep, feature=key)
        length, first = None, None
        for key, spec in self.features.items():
            if not (spec.is_string and isinstance(frames[key], str)):
                length, first = _length(frames[key], key, ep), key
                break
        if length is None:
            raise FeatureError("cannot tell the episode length: every feature is one string",
                               episode=ep)
        if length == 0:
            raise FeatureError("episode has no frames", episode=ep, feature=first)
        values = {k: validate_values(k, spec, frames[k], length, episode=ep)
                  for k, spec in self.features.items()}
        task_list = _check_tasks(tasks, length, ep)

        stats = {k: feature_stats(values[k], spec)
                 for k, spec in self.features.items() if not spec.is_string}
        columns = {k: to_arrow(values[k], spec) for k, spec in self.features.items()}
        frame_index = np.arange(length, dtype=np.int64)
        columns[keys.TIMESTAMP] = pa.array(_timestamps(frame_index, self.fps))
        columns[keys.FRAME_INDEX] = pa.array(frame_index)
        columns[keys.EPISODE_INDEX] = pa.array(np.full(length, ep, dtype=np.int64))
        columns[_TASK_COL] = pa.array(task_list, type=pa.string())
        table = pa.table(columns)
        unique_tasks = list(dict.fromkeys(task_list))

        ppath = self.staging / _episode_name(ep, "parquet")
        jpath = self.staging / _episode_name(ep, "json")
        if jpath.exists():  # overwrite: un-commit first
            self._done.discard(ep)
            jpath.unlink()
        _parquet_write(ppath, table)
        save_json(jpath, {
            "episode_index": ep,
            "length": length,
            "tasks": unique_tasks,
            "parquet_bytes": ppath.stat().st_size,
            "stats": stats_to_json(stats),
        })
        self._done.add(ep)
        return ep

    # ------------------------------------------------------------------ finalize

    def finalize(self) -> Path:
        """Pack every staged episode into the v3 layout under ``root`` (see module doc)."""
        done = sorted(self.completed_episodes())
        if not done:
            raise StagingError("no staged episodes to finalize", file=self.staging)
        missing = sorted(set(range(done[-1] + 1)) - set(done))
        if missing:
            raise EpisodeIndexError(
                f"episodes must be contiguous from 0: {len(missing)} missing (first {missing[0]}); "
                "stage them or re-index", file=self.staging, episode=missing[0])
        metas = [self._staged_meta(i, strict=True) for i in done]
        for leftover in self.root.glob(".build-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        for leftover in self.root.glob(".old-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        build = self.root / f".build-{secrets.token_hex(4)}"
        build.mkdir(parents=True)
        try:
            self._build(build, metas)
            self._swap_in(build)
        finally:
            shutil.rmtree(build, ignore_errors=True)
        return self.root

    def _all_features(self) -> dict[str, FeatureSpec]:
        return {**self.features, **DEFAULT_FEATURES}

    def _build(self, build: Path, metas: list[dict[str, Any]]) -> None:
        features = self._all_features()
        task_index: dict[str, int] = {}
        for m in metas:
            for t in m["tasks"]:
                task_index.setdefault(t, len(task_index))
        lengths = [int(m["length"]) for m in metas]
        total = sum(lengths)

        accs: dict[str, QuantileAccumulator] = {}
        for k, spec in features.items():
            if spec.is_string:
                continue
            stride = 1 if spec.is_image else QuantileAccumulator.stride_for(total, spec.size)
            accs[k] = QuantileAccumulator(spec, stride)

        schema = pa.schema([(k, arrow_type(s)) for k, s in features.items()])
        limit = self.data_file_size_mb * 1024 * 1024
        records: list[dict[str, Any]] = []
        ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
        chunk = file = 0
        current_bytes = 0
        writer: pq.ParquetWriter | None = None
        sink = None
        start = 0
        try:
            for m in metas:
                ep = int(m["episode_index"])
                ppath = self.staging / _episode_name(ep, "parquet")
                est = int(m["parquet_bytes"])
                if writer is not None and current_bytes + est > limit:
                    writer.close()
                    sink.close()
                    writer = None
                    file += 1
                    if file >= self.chunks_size:
                        chunk, file = chunk + 1, 0
                if writer is None:
                    path = build / DATA_PATH.format(chunk_index=chunk, file_index=file)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    sink = open(path, "wb")
                    writer = pq.ParquetWriter(sink, schema, compression="snappy",
                                              use_dictionary=False, write_page_checksum=True)
                    current_bytes = 0
                table = self._read_staged(ppath, ep, int(m["length"]))
                n = table.num_rows
                tasks = table.column(_TASK_COL).to_pylist()
                extra = {
                    keys.INDEX: np.arange(start, start + n, dtype=np.int64),
                    keys.TASK_INDEX: np.array([task_index[t] for t in tasks], dtype=np.int64),
                }
                cols = {}
                for k in features:
                    cols[k] = pa.array(extra[k]) if k in extra else table.column(k)
                out = pa.table(cols).cast(schema)
                writer.write_table(out, row_group_size=max(1, n))
                current_bytes += est

                stats = stats_from_json(m["stats"])
                for k in DEFAULT_FEATURES:
                    v = extra[k] if k in extra else table.column(k).to_numpy()
                    stats[k] = feature_stats(v, DEFAULT_FEATURES[k])
                    accs[k].add(v)
                for k, spec in self.features.items():
                    if spec.is_string:
                        continue
                    if spec.is_image:
                        blobs = image_bytes(table.column(k), feature=k)
                        idx = image_sample_indices(n)
                        frames = np.stack([decode_image(blobs[int(i)].as_py(), spec, feature=k,
                                                        frame=int(i)) for i in idx])
                        accs[k].add(frames)
                    else:
                        accs[k].add(from_arrow(table.column(k), spec, feature=k))
                ep_stats.append(stats)
                records.append({
                    "episode_index": ep,
                    "tasks": list(m["tasks"]),
                    "length": n,
                    "data/chunk_index": chunk,
                    "data/file_index": file,
                    "dataset_from_index": start,
                    "dataset_to_index": start + n,
                })
                start += n
        finally:
            if writer is not None:
                writer.close()
                sink.close()

        # stats
        dataset_stats = aggregate_stats(ep_stats)
        for k, acc in accs.items():
            dataset_stats[k].update(acc.quantiles())
        order = [k for k in features if k in dataset_stats]
        save_json(build / STATS_PATH, stats_to_json({k: dataset_stats[k] for k in order}))

        # tasks
        import pandas as pd  # lazy: pandas only for the tasks table

        df = pd.DataFrame({"task_index": np.arange(len(task_index), dtype=np.int64)},
                          index=pd.Index(list(task_index), name="task"))
        tasks_table = pa.Table.from_pandas(df)
        tasks_table = tasks_table.cast(pa.schema(
            [("task_index", pa.int64()), ("task", pa.string())], metadata=tasks_table.schema.metadata))
        _parquet_write(build / TASKS_PATH, tasks_table)

        # episodes
        cols: dict[str, pa.Array] = {
            "episode_index": pa.array([r["episode_index"] for r in records], pa.int64()),
            "tasks": pa.array([r["tasks"] for r in records], pa.list_(pa.string())),
            "length": pa.array([r["length"] for r in records], pa.int64()),
        }
        for c in ("data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index"):
            cols[c] = pa.array([r[c] for r in records], pa.int64())
        cols["meta/episodes/chunk_index"] = pa.array(np.zeros(len(records), np.int64))
        cols["meta/episodes/file_index"] = pa.array(np.zeros(len(records), np.int64))
        for k in order:
            for s in dataset_stats[k]:
                if s != "count" and s not in ep_stats[0][k]:
                    continue
                vals = [stats_to_json({k: {s: st[k][s]}})[k][s] for st in ep_stats]
                cols[f"stats/{k}/{s}"] = pa.array(vals, type=_stat_type(np.asarray(ep_stats[0][k][s]), s))
        _parquet_write(build / EPISODES_PATH.format(chunk_index=0, file_index=0), pa.table(cols))

        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(records),
            "total_frames": total,
            "total_tasks": len(task_index),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_file_size_mb,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(records)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": {k: s.to_json() for k, s in features.items()},
        }
        save_json(build / INFO_PATH, info)

    def _read_staged(self, path: Path, ep: int, length: int) -> pa.Table:
        try:
            table = pq.read_table(path, page_checksum_verification=True)
        except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
            raise DatasetFileError(f"cannot read staged episode: {exc}", file=path, episode=ep) from None
        if table.num_rows != length:
            raise DatasetFileError(f"staged episode has {table.num_rows} frames, its json says {length}",
                                   file=path, episode=ep)
        return table

    def _swap_in(self, build: Path) -> None:
        old = self.root / f".old-{secrets.token_hex(4)}"
        old.mkdir()
        moved_out: list[str] = []
        moved_in: list[str] = []
        try:
            for name in ("meta", "data", "videos"):  # meta first: the old dataset disappears whole
                if (self.root / name).exists():
                    os.replace(self.root / name, old / name)
                    moved_out.append(name)
            for name in ("data", "meta"):  # meta (info.json) arrives last
                os.replace(build / name, self.root / name)
                moved_in.append(name)
        except BaseException:
            for name in moved_in:
                shutil.rmtree(self.root / name, ignore_errors=True)
            for name in moved_out:
                os.replace(old / name, self.root / name)
            raise
        finally:
            shutil.rmtree(old, ignore_errors=True)


def _stat_type(example: np.ndarray, stat: str) -> pa.DataType:
    t: pa.DataType = pa.int64() if stat == "count" else pa.float64()
    for _ in range(max(1, example.ndim)):
        t = pa.list_(t)
    return t


def _timestamps(frame_index: np.ndarray, fps: float) -> np.ndarray:
    """``frame_index / fps`` as float32 (the one formula the reader checks against)."""
    return (frame_index.astype(np.float64) / float(fps)).astype(np.float32)


def _length(values: Any, key: str, ep: int) -> int:
    try:
        return len(values)
    except TypeError:
        raise FeatureError(f"expected per-frame values, got {type(values).__name__}",
                           episode=ep, feature=key) from None


def _check_tasks(tasks: str | Sequence[str], length: int, ep: int) -> list[str]:
    if isinstance(tasks, str):
        tasks = [tasks] * length
    try:
        tasks = list(tasks)
    except TypeError:
        raise FeatureError(f"tasks must be a string or a list of strings, got {type(tasks).__name__}",
                           episode=ep, feature=keys.TASK) from None
    if len(tasks) != length:
        raise FeatureError(f"has {len(tasks)} entries, expected 1 or {length}",
                           episode=ep, feature=keys.TASK)
    for i, t in enumerate(tasks):
        if not isinstance(t, str) or not t:
            raise FeatureError(f"task must be a non-empty string, got {t!r}", episode=ep,
                               feature=keys.TASK, frame=i)
    return tasks
