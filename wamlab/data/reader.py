"""Read LeRobot v3 datasets (wamlab's and others') lazily, with validation.

:class:`WamDataset` opens ``meta/`` eagerly (info.json, the episodes table, tasks,
stats) and checks it:

* ``codebase_version`` is v3.x; ``fps`` > 0; every feature has a known dtype and a
  shape; the standard columns are declared; ``total_episodes`` / ``total_frames`` /
  ``total_tasks`` agree with the episodes and tasks tables;
* ``data_path`` (and ``video_path``) are relative templates with only the LeRobot
  fields, no absolute part, no ``..``, and every path they give resolves (symlinks
  followed) inside the dataset's root: a dataset from elsewhere can never make wamlab
  read or write outside its folder. wamlab never writes to a dataset it reads;
* episode indices are ``0..N-1`` without gaps and ``dataset_from_index`` /
  ``dataset_to_index`` tile ``0..total_frames`` contiguously.

Episode data is read on first use: only the row groups and columns needed, kept in a
small LRU cache (``cache_mb``, per process; DataLoader workers start empty), together
with the image frames decoded so far (each frame is decoded at most once while its
episode stays cached). Loading an episode checks its rows: ``episode_index``,
a contiguous global ``index``, ``frame_index = 0..T-1``, ``timestamp = frame_index / fps``
(within ``tolerance_s``), ``task_index`` in range, every feature's shape against
info.json, and finite values in float features (always for ``action``). Each failure
raises a :class:`~wamlab.data.errors.DatasetError` subclass naming the file, episode,
feature and frame. :meth:`WamDataset.check` loads everything to find them all up front.

``key_map`` renames a foreign dataset's keys to wamlab's (e.g.
``{"observation.images.top": "observation.images.head"}``); features, stats and
returned dicts then use the new names.
"""

from __future__ import annotations

import math
import os
import string
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from wamlab import keys
from wamlab.data.errors import (
    DatasetError,
    DatasetFileError,
    DatasetFileNotFoundError,
    EpisodeIndexError,
    FeatureError,
    InfoError,
    NonFiniteError,
    OutOfRangeError,
    StatsError,
    TimestampError,
    UnsafePathError,
    UnsupportedFeatureError,
)
from wamlab.data.features import (
    DEFAULT_FEATURES,
    FeatureSpec,
    decode_image,
    from_arrow,
    image_bytes,
)
from wamlab.data.stats import stats_from_json
from wamlab.io import CorruptFileError, load_json

__all__ = ["WamDataset"]

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
_DATA_FIELDS = {"chunk_index", "file_index"}
_VIDEO_FIELDS = {"video_key", "chunk_index", "file_index"}
_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index",
                    "dataset_from_index", "dataset_to_index")


def _check_template(template: Any, fields: set[str], name: str, info_path: Path) -> str:
    if not isinstance(template, str) or not template:
        raise InfoError(f"{name} must be a non-empty string template, got {template!r}", file=info_path)
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise InfoError(f"{name} {template!r} is not a valid template: {exc}", file=info_path) from None
    for _, field, spec, conv in parsed:
        if field is None:
            continue
        if field not in fields or conv is not None or (spec and not spec.rstrip("d").isdigit()
                                                        and spec not in ("", "d")):
            raise InfoError(f"{name} {template!r} may only use the fields {sorted(fields)} "
                            f"(with an integer width), got {{{field}}}", file=info_path)
    _check_relative(template, name, info_path)
    return template


def _check_relative(rel: str, what: str, file: Path) -> None:
    p = PurePosixPath(rel)
    if "\\" in rel or p.is_absolute() or rel.startswith("~") or ":" in (p.parts[0] if p.parts else ""):
        raise UnsafePathError(f"{what} {rel!r} must be a relative path inside the dataset", file=file)
    if ".." in p.parts:
        raise UnsafePathError(f"{what} {rel!r} must not contain '..'", file=file)


def _int(value: Any, what: str, file: Path, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise InfoError(f"{what} must be an int >= {minimum}, got {value!r}", file=file)
    return int(value)


class _DecodedFrames:
    """An episode's decoded image frames, filled on demand (``done`` marks the filled ones)."""

    def __init__(self, length: int, spec: FeatureSpec):
        dtype = np.uint16 if spec.is_depth else np.uint8
        self.frames = np.empty((length, *spec.shape), dtype=dtype)
        self.done = np.zeros(length, dtype=bool)
        self.nbytes = self.frames.nbytes


class WamDataset:
    """A LeRobot v3 dataset on disk (see the module docstring for the checks).

    Args:
        root: the dataset folder (holding ``meta/`` and ``data/``).
        key_map: stored key -> key to expose (for datasets wamlab did not write).
        cache_mb: memory budget of the decoded-column cache.
        tolerance_s: allowed ``|timestamp - frame_index / fps|``.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        key_map: Mapping[str, str] | None = None,
        *,
        cache_mb: float = 256,
        tolerance_s: float = 1e-4,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetFileNotFoundError("dataset folder not found", file=self.root)
        self._real_root = self.root.resolve()
        self.tolerance_s = float(tolerance_s)
        self.cache_bytes = int(cache_mb * 1024 * 1024)
        self._cache: OrderedDict[tuple[int, str], Any] = OrderedDict()
        self._cache_used = 0
        self._checked: set[int] = set()
        self._row_groups: dict[Path, np.ndarray] = {}

        info_path = self._safe(INFO_PATH, "info.json")
        self.info = self._load_json(info_path)
        self._load_info(info_path)
        self._set_key_map(key_map or {}, info_path)
        self._load_episodes()
        self._load_tasks()
        stats_path = self._safe(STATS_PATH, "stats.json")
        if stats_path.is_file():
            raw = self._load_json(stats_path)
            try:
                stats = stats_from_json(raw)
            except (ValueError, TypeError) as exc:
                raise DatasetFileError(f"invalid stats: {exc}", file=stats_path) from None
            self._check_stats_finite(stats, stats_path)
            self.stats = {self._from_stored.get(k, k): v for k, v in stats.items()}
        else:
            self.stats = {}

    def _check_stats_finite(self, stats: Mapping[str, Any], path: Path) -> None:
        """Stats of features that must be finite are finite (NaN is stored as null)."""
        for k, spec in self._stored.items():
            if k not in stats or spec.is_string or (spec.is_float and spec.allow_nan):
                continue
            for name, value in stats[k].items():
                arr = np.asarray(value)
                if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                    raise StatsError(f"stat {name!r} is not finite (NaN, null or infinite): the statistics "
                                     "are corrupt; recompute them (wamlab.data.stats) or restore the file",
                                     file=path, feature=self._from_stored.get(k, k))

    # ------------------------------------------------------------------ metadata

    def _safe(self, rel: str, what: str) -> Path:
        """``root / rel``, refusing anything that resolves outside the root."""
        _check_relative(rel, what, self.root / INFO_PATH)
        path = self.root / rel
        try:
            path.resolve().relative_to(self._real_root)
        except ValueError:
            raise UnsafePathError(f"{what} {rel!r} resolves outside the dataset "
                                  f"(to {path.resolve()})", file=path) from None
        return path

    def _load_json(self, path: Path) -> Any:
        try:
            return load_json(path)
        except FileNotFoundError:
            raise DatasetFileNotFoundError("file not found (is this a LeRobot v3 dataset, and "
                                           "did finalize complete?)", file=path) from None
        except CorruptFileError as exc:
            raise DatasetFileError(f"corrupt JSON: {exc}", file=path) from None

    def _load_info(self, info_path: Path) -> None:
        info = self.info
        if not isinstance(info, dict):
            raise InfoError("info.json must hold an object", file=info_path)
        version = info.get("codebase_version")
        if not isinstance(version, str) or not version.startswith("v3."):
            raise InfoError(f"codebase_version {version!r} is not supported (LeRobot v3.x only)",
                            file=info_path)
        fps = info.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
            raise InfoError(f"fps must be a positive number, got {fps!r}", file=info_path)
        self.fps = fps
        feats = info.get("features")
        if not isinstance(feats, dict) or not feats:
            raise InfoError("features must be a non-empty object", file=info_path)
        specs: dict[str, FeatureSpec] = {}
        for key, d in feats.items():
            try:
                specs[key] = FeatureSpec.from_json(d, key)
            except FeatureError as exc:
                raise InfoError(exc.reason, file=info_path, feature=key) from None
        for key in DEFAULT_FEATURES:
            if key not in specs:
                raise InfoError("standard column is not declared in features", file=info_path,
                                feature=key)
            if not specs[key].is_numeric or specs[key].shape != (1,):
                raise InfoError(f"standard column must be a numeric scalar, got {specs[key]}",
                                file=info_path, feature=key)
        self._stored = specs
        self.total_episodes = _int(info.get("total_episodes"), "total_episodes", info_path)
        self.total_frames = _int(info.get("total_frames"), "total_frames", info_path)
        self.total_tasks = _int(info.get("total_tasks"), "total_tasks", info_path)
        self.data_path = _check_template(info.get("data_path"), _DATA_FIELDS, "data_path", info_path)
        vp = info.get("video_path")
        has_video = any(s.is_video for s in specs.values())
        self.video_path = (_check_template(vp, _VIDEO_FIELDS, "video_path", info_path)
                           if vp is not None or has_video else None)
        self.robot_type = info.get("robot_type")

    def _set_key_map(self, key_map: Mapping[str, str], info_path: Path) -> None:
        to_new: dict[str, str] = {}
        for old, new in key_map.items():
            if old not in self._stored:
                raise InfoError(f"key_map source is not a feature of this dataset "
                                f"(have: {', '.join(self._stored)})", file=info_path, feature=old)
            if old in DEFAULT_FEATURES:
                raise InfoError("standard columns cannot be renamed", file=info_path, feature=old)
            if not isinstance(new, str) or not new or new in DEFAULT_FEATURES or new == keys.TASK:
                raise InfoError(f"invalid key_map target {new!r}", file=info_path, feature=old)
            to_new[old] = new
        exposed = [to_new.get(k, k) for k in self._stored]
        dupes = {k for k in exposed if exposed.count(k) > 1}
        if dupes:
            raise InfoError(f"key_map makes keys collide: {sorted(dupes)}", file=info_path)
        self._from_stored = to_new
        self._to_stored = {to_new.get(k, k): k for k in self._stored}
        self.features: dict[str, FeatureSpec] = {to_new.get(k, k): s for k, s in self._stored.items()}

    def _load_episodes(self) -> None:
        edir = self._safe(EPISODES_DIR, "episodes folder")
        files = sorted(edir.glob("chunk-*/file-*.parquet")) if edir.is_dir() else []
        if not files:
            raise DatasetFileNotFoundError("no episodes metadata (meta/episodes/chunk-*/file-*.parquet)",
                                           file=edir)
        tables = []
        for f in files:
            self._safe(str(f.relative_to(self.root).as_posix()), "episodes file")
            t = self._read_table(f, columns=None)
            missing = [c for c in _EPISODE_COLUMNS if c not in t.column_names]
            if missing:
                raise DatasetFileError(f"episodes table lacks columns {missing}", file=f)
            cols = {c: t.column(c) for c in _EPISODE_COLUMNS}
            if "tasks" in t.column_names:
                cols["tasks"] = t.column("tasks")
            tables.append((f, cols))
        ep_file: list[Path] = []
        arrays: dict[str, list[np.ndarray]] = {c: [] for c in _EPISODE_COLUMNS}
        tasks: list[list[str]] = []
        for f, cols in tables:
            n = len(cols["episode_index"])
            for c in _EPISODE_COLUMNS:
                col = cols[c]
                if col.null_count or not pa.types.is_integer(col.type):
                    raise DatasetFileError(f"column {c!r} must be non-null integers", file=f)
                arrays[c].append(col.to_numpy())
            tasks.extend(cols["tasks"].to_pylist() if "tasks" in cols else [[]] * n)
            ep_file.extend([f] * n)
        ep = {c: np.concatenate(v).astype(np.int64) for c, v in arrays.items()}
        order = np.argsort(ep["episode_index"], kind="stable")
        ep = {c: v[order] for c, v in ep.items()}
        ep_file = [ep_file[i] for i in order]
        tasks = [tasks[i] for i in order]
        n = len(order)
        expect = np.arange(n)
        if (ep["episode_index"] != expect).any():
            i = int(np.flatnonzero(ep["episode_index"] != expect)[0])
            dup = i > 0 and ep["episode_index"][i] == ep["episode_index"][i - 1]
            raise EpisodeIndexError(
                f"episode indices must be 0..{n - 1} without gaps: "
                + ("duplicate" if dup else f"found {int(ep['episode_index'][i])} where {i} belongs"),
                file=ep_file[i], episode=i)
        if n and ep["dataset_from_index"][0] != 0:
            raise EpisodeIndexError("dataset_from_index of the first episode must be 0",
                                    file=ep_file[0], episode=0)
        for i in range(n):
            fr, to, ln = ep["dataset_from_index"][i], ep["dataset_to_index"][i], ep["length"][i]
            if ln < 1 or to - fr != ln:
                raise EpisodeIndexError(f"length {ln} disagrees with index range [{fr}, {to})",
                                        file=ep_file[i], episode=i)
            if i and fr != ep["dataset_to_index"][i - 1]:
                raise EpisodeIndexError(
                    f"global index not contiguous: starts at {fr}, previous episode ends at "
                    f"{ep['dataset_to_index'][i - 1]}", file=ep_file[i], episode=i)
            if ep["data/chunk_index"][i] < 0 or ep["data/file_index"][i] < 0:
                raise DatasetFileError("negative chunk/file index", file=ep_file[i], episode=i)
        info_path = self.root / INFO_PATH
        if n != self.total_episodes:
            raise InfoError(f"total_episodes is {self.total_episodes} but the episodes table has {n}",
                            file=info_path)
        frames = int(ep["length"].sum()) if n else 0
        if frames != self.total_frames:
            raise InfoError(f"total_frames is {self.total_frames} but the episodes sum to {frames}",
                            file=info_path)
        self._ep = ep
        self._ep_tasks = tasks
        self._ep_meta_file = ep_file
        # each data file holds a contiguous run of episodes: an episode's first row is
        # its dataset_from_index minus the file's first index
        self._file_start: dict[tuple[int, int], int] = {}
        for i in range(n):
            fk = (int(ep["data/chunk_index"][i]), int(ep["data/file_index"][i]))
            self._file_start[fk] = min(self._file_start.get(fk, 1 << 62), int(ep["dataset_from_index"][i]))

    def _load_tasks(self) -> None:
        path = self._safe(TASKS_PATH, "tasks file")
        t = self._read_table(path, columns=None)
        names = t.column_names
        text_col = next((c for c in ("task", "__index_level_0__") if c in names), None)
        if text_col is None or "task_index" not in names:
            raise DatasetFileError(f"tasks table needs 'task_index' and 'task' columns, has {names}",
                                   file=path)
        tcol = t.column("task_index")
        if tcol.null_count or not pa.types.is_integer(tcol.type):
            raise DatasetFileError(f"column 'task_index' must be non-null integers, got {tcol.type}",
                                   file=path)
        idx = tcol.to_numpy()
        text = t.column(text_col).to_pylist()
        tasks: list[str | None] = [None] * len(idx)
        for i, s in zip(idx, text):
            if not 0 <= i < len(idx) or tasks[i] is not None or not isinstance(s, str):
                raise DatasetFileError("task_index must be 0..n-1, each once, with string tasks",
                                       file=path)
            tasks[i] = s
        if len(tasks) != self.total_tasks:
            raise InfoError(f"total_tasks is {self.total_tasks} but tasks.parquet has {len(tasks)}",
                            file=self.root / INFO_PATH)
        self.tasks: list[str] = tasks  # type: ignore[assignment]

    def _read_table(self, path: Path, columns: list[str] | None) -> pa.Table:
        if not path.is_file():
            raise DatasetFileNotFoundError("file not found", file=path)
        try:
            table = pq.read_table(path, columns=columns, page_checksum_verification=True)
            table.column_names  # noqa: B018 - a corrupt footer can hold names that are not UTF-8
            return table
        except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
            raise DatasetFileError(f"cannot read parquet (missing, truncated or corrupt): {exc}",
                                   file=path) from None

    # ------------------------------------------------------------------ public metadata

    @property
    def num_episodes(self) -> int:
        return self.total_episodes

    @property
    def num_frames(self) -> int:
        return self.total_frames

    def __len__(self) -> int:
        return self.total_frames

    def __repr__(self) -> str:
        return (f"WamDataset({os.fspath(self.root)!r}, episodes={self.num_episodes}, "
                f"frames={self.num_frames}, fps={self.fps}, features={list(self.features)})")

    def _check_episode(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < self.num_episodes:
            raise OutOfRangeError(f"episode {i!r} out of range 0..{self.num_episodes - 1}", file=self.root)
        return int(i)

    def episode_range(self, i: int) -> range:
        """Global frame indices of episode ``i``."""
        i = self._check_episode(i)
        return range(int(self._ep["dataset_from_index"][i]), int(self._ep["dataset_to_index"][i]))

    def episode_length(self, i: int) -> int:
        return int(self._ep["length"][self._check_episode(i)])

    @property
    def episode_lengths(self) -> np.ndarray:
        return self._ep["length"].copy()

    def episode_tasks(self, i: int) -> list[str]:
        return list(self._ep_tasks[self._check_episode(i)] or [])

    def episode_of(self, index: int | np.ndarray) -> np.ndarray | int:
        """Episode holding global frame ``index`` (vectorised)."""
        idx = np.asarray(index)
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise OutOfRangeError(f"frame index out of range 0..{self.num_frames - 1}", file=self.root)
        ep = np.searchsorted(self._ep["dataset_to_index"], idx, side="right")
        return int(ep) if np.ndim(index) == 0 else ep

    def data_file(self, i: int) -> Path:
        """The data file holding episode ``i`` (checked to lie inside the root)."""
        i = self._check_episode(i)
        rel = self.data_path.format(chunk_index=int(self._ep["data/chunk_index"][i]),
                                    file_index=int(self._ep["data/file_index"][i]))
        return self._safe(rel, "data file")

    # ------------------------------------------------------------------ loading

    def _cache_get(self, key: tuple[int, str]) -> Any:
        value = self._cache.get(key)
        if value is not None:
            self._cache.move_to_end(key)
        return value

    def _cache_put(self, key: tuple[int, str], value: Any) -> None:
        size = value.nbytes if hasattr(value, "nbytes") else 0
        self._cache[key] = value
        self._cache_used += size
        while self._cache_used > self.cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_used -= old.nbytes if hasattr(old, "nbytes") else 0

    def _read_rows(self, i: int, stored_cols: list[str]) -> pa.Table:
        path = self.data_file(i)
        fk = (int(self._ep["data/chunk_index"][i]), int(self._ep["data/file_index"][i]))
        start = int(self._ep["dataset_from_index"][i]) - self._file_start[fk]
        length = int(self._ep["length"][i])
        if not path.is_file():
            raise DatasetFileNotFoundError("data file not found", file=path, episode=i)
        try:
            pf = pq.ParquetFile(path, page_checksum_verification=True)
            with pf:
                names = pf.schema_arrow.names
                for c in stored_cols:
                    if c not in names:
                        feat = self._from_stored.get(c, c)
                        raise FeatureError("column is missing from the data file", file=path,
                                           episode=i, feature=feat)
                md = pf.metadata
                sizes = np.array([md.row_group(g).num_rows for g in range(md.num_row_groups)],
                                 dtype=np.int64)
                bounds = np.concatenate([[0], np.cumsum(sizes)])
                if bounds[-1] < start + length:
                    raise DatasetFileError(
                        f"file has {int(bounds[-1])} rows but the episode needs rows "
                        f"{start}..{start + length - 1} (truncated?)", file=path, episode=i)
                groups = [g for g in range(len(sizes))
                          if bounds[g] < start + length and bounds[g + 1] > start]
                try:
                    table = pf.read_row_groups(groups, columns=stored_cols)
                except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
                    bad = self._corrupt_column(pf, groups, stored_cols)
                    raise DatasetFileError(
                        f"cannot read parquet (a page fails its checksum, or is truncated or corrupt): {exc}",
                        file=path, episode=i, feature=None if bad is None else self._from_stored.get(bad, bad),
                    ) from None
        except DatasetError:
            raise
        except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
            raise DatasetFileError(f"cannot read parquet (truncated or corrupt): {exc}",
                                   file=path, episode=i) from None
        return table.slice(start - int(bounds[groups[0]]), length)

    @staticmethod
    def _corrupt_column(pf: pq.ParquetFile, groups: list[int], columns: list[str]) -> str | None:
        """The first of ``columns`` whose pages in ``groups`` cannot be read (None if each
        reads on its own)."""
        for c in columns:
            try:
                pf.read_row_groups(groups, columns=[c])
            except (OSError, pa.ArrowException, UnicodeDecodeError):
                return c
        return None

    def _validate_rows(self, i: int, table: pa.Table) -> None:
        path = self.data_file(i)
        n = table.num_rows
        fr = int(self._ep["dataset_from_index"][i])

        def col(k: str) -> np.ndarray:
            return from_arrow(table.column(k), DEFAULT_FEATURES[k] if k != keys.TIMESTAMP
                              else FeatureSpec("float64", (1,)), feature=k)

        try:
            epi, idx, fidx, ts, tidx = (col(k) for k in (keys.EPISODE_INDEX, keys.INDEX,
                                                          keys.FRAME_INDEX, keys.TIMESTAMP,
                                                          keys.TASK_INDEX))
        except FeatureError as exc:
            raise FeatureError(exc.reason, file=path, episode=i, feature=exc.feature,
                               frame=exc.frame) from None
        bad = np.flatnonzero(epi != i)
        if bad.size:
            raise EpisodeIndexError(f"row has episode_index {int(epi[bad[0]])}; the rows of "
                                    "episodes are out of place", file=path, episode=i,
                                    frame=int(bad[0]))
        bad = np.flatnonzero(idx != np.arange(fr, fr + n))
        if bad.size:
            k = int(bad[0])
            raise EpisodeIndexError(f"global index not contiguous: index {int(idx[k])} where "
                                    f"{fr + k} belongs", file=path, episode=i, feature=keys.INDEX,
                                    frame=k)
        bad = np.flatnonzero(fidx != np.arange(n))
        if bad.size:
            k = int(bad[0])
            raise TimestampError(f"frame_index {int(fidx[k])} where {k} belongs", file=path,
                                 episode=i, feature=keys.FRAME_INDEX, frame=k)
        expected = np.arange(n, dtype=np.float64) / float(self.fps)
        err = np.abs(ts - expected)
        bad = np.flatnonzero(~(err <= self.tolerance_s))
        if bad.size:
            k = int(bad[0])
            raise TimestampError(f"timestamp {ts[k]!r} != frame_index / fps = {expected[k]!r} "
                                 f"(tolerance {self.tolerance_s} s)", file=path, episode=i,
                                 feature=keys.TIMESTAMP, frame=k)
        bad = np.flatnonzero((tidx < 0) | (tidx >= len(self.tasks)))
        if bad.size:
            k = int(bad[0])
            raise DatasetFileError(f"task_index {int(tidx[k])} is not in tasks.parquet", file=path,
                                   episode=i, feature=keys.TASK_INDEX, frame=k)

    def _columns(self, i: int, names: Iterable[str]) -> dict[str, Any]:
        """Stored columns of episode ``i``: arrays (images: their PNG bytes), validated."""
        names = list(dict.fromkeys(names))
        out: dict[str, Any] = {}
        missing = []
        for k in names:
            v = self._cache_get((i, k))
            if v is None:
                missing.append(k)
            else:
                out[k] = v
        need_check = i not in self._checked
        if missing or need_check:
            read = list(missing)
            if need_check:
                read += [k for k in DEFAULT_FEATURES if k not in read]
            table = self._read_rows(i, read)
            if need_check:
                self._validate_rows(i, table)
                self._checked.add(i)
            for k in missing:
                value = self._convert(i, k, table.column(k))
                self._cache_put((i, k), value)
                out[k] = value
        return out

    def _convert(self, i: int, stored: str, column: pa.ChunkedArray) -> Any:
        spec = self._stored[stored]
        feat = self._from_stored.get(stored, stored)
        path = self.data_file(i)
        try:
            if spec.is_image:
                return image_bytes(column, feature=feat)
            values = from_arrow(column, spec, feature=feat)
        except FeatureError as exc:
            raise type(exc)(exc.reason, file=path, episode=i, feature=feat, frame=exc.frame) from None
        if spec.is_float and (not spec.allow_nan or stored == keys.ACTION or feat == keys.ACTION):
            finite = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            if not finite.all():
                k = int(np.flatnonzero(~finite)[0])
                what = "NaN" if np.isnan(values[k]).any() else "infinite value"
                raise NonFiniteError(f"{what} in a float feature", file=path, episode=i,
                                     feature=feat, frame=k)
        return values

    def _resolve_keys(self, keys_: Sequence[str] | None, i: int | None = None) -> list[str]:
        if keys_ is None:
            keys_ = [k for k in self.features] + [keys.TASK]
        out = []
        for k in keys_:
            if k == keys.TASK:
                out.append(k)
                continue
            if k not in self.features:
                raise FeatureError(f"not a feature of this dataset (have: {', '.join(self.features)})",
                                   file=self.root, feature=k)
            if self.features[k].is_video:
                raise UnsupportedFeatureError(
                    "mp4 'video' features cannot be decoded here (no video decoder is available "
                    "offline); request the other keys, or convert the videos to 'image' features",
                    file=self._video_file(i, self._to_stored[k]), feature=k)
            out.append(k)
        return out

    def _video_file(self, i: int | None, stored: str) -> Path:
        if self.video_path is None:
            return self.root / "videos" / stored
        try:
            rel = self.video_path.format(video_key=stored, chunk_index=0, file_index=0)
        except (KeyError, IndexError, ValueError):
            return self.root / "videos"
        return self.root / rel

    def episode_frames(self, i: int, local: np.ndarray | Sequence[int],
                       keys_: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Frames ``local`` (indices within episode ``i``) of the given keys.

        Numeric features ``[n, *shape]`` (``[n]`` for scalars); RGB images uint8
        ``[n, H, W, 3]``; depth uint16 millimetres ``[n, H, W]``; strings (and
        ``task``) an object array of str.
        """
        i = self._check_episode(i)
        local = np.asarray(local, dtype=np.int64).reshape(-1)
        length = self.episode_length(i)
        if local.size and (local.min() < 0 or local.max() >= length):
            raise OutOfRangeError(f"frame index out of range 0..{length - 1}", file=self.root, episode=i)
        want = self._resolve_keys(keys_, i)
        stored = [self._to_stored[k] for k in want if k != keys.TASK]
        if keys.TASK in want:
            stored.append(keys.TASK_INDEX)
        cols = self._columns(i, stored)
        out: dict[str, np.ndarray] = {}
        for k in want:
            if k == keys.TASK:
                tidx = cols[keys.TASK_INDEX][local]
                out[k] = np.asarray([self.tasks[int(t)] for t in tidx], dtype=object)
                continue
            s = self._to_stored[k]
            spec = self._stored[s]
            if spec.is_image:
                out[k] = self._decoded(i, s, k, cols[s], local)
            else:
                out[k] = cols[s][local]
        return out

    def _decoded(self, i: int, stored: str, feat: str, blobs: pa.Array, local: np.ndarray
                 ) -> np.ndarray:
        """Decoded frames ``local`` of an image column; decoded frames stay in the cache."""
        spec = self._stored[stored]
        entry = self._cache_get((i, "decoded:" + stored))
        if entry is None:
            entry = _DecodedFrames(len(blobs), spec)
            self._cache_put((i, "decoded:" + stored), entry)
        todo = np.unique(local[~entry.done[local]]) if local.size else local
        for j in todo:
            try:
                entry.frames[j] = decode_image(blobs[int(j)].as_py(), spec, feature=feat, frame=int(j))
            except FeatureError as exc:
                raise FeatureError(exc.reason, file=self.data_file(i), episode=i, feature=feat,
                                   frame=exc.frame) from None
            entry.done[j] = True
        return entry.frames[local]

    def episode(self, i: int, keys: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Every frame of episode ``i``: all features (or ``keys``) plus ``task``."""
        return self.episode_frames(i, np.arange(self.episode_length(i)), keys)

    def frames(self, indices: Sequence[int] | np.ndarray, keys: Sequence[str] | None = None
               ) -> dict[str, np.ndarray]:
        """Frames at global ``indices`` (any order, any episodes), stacked per key."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        eps = np.asarray(self.episode_of(idx)).reshape(-1)
        parts: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
        for e in np.unique(eps):
            sel = np.flatnonzero(eps == e)
            local = idx[sel] - int(self._ep["dataset_from_index"][e])
            parts.append((sel, self.episode_frames(int(e), local, keys)))
        want = self._resolve_keys(keys)
        out: dict[str, np.ndarray] = {}
        for k in want:
            if not parts:
                out[k] = np.zeros((0,))
                continue
            first = parts[0][1][k]
            arr = np.empty((len(idx), *first.shape[1:]), dtype=first.dtype)
            for sel, d in parts:
                arr[sel] = d[k]
            out[k] = arr
        return out

    def __getitem__(self, index: int) -> dict[str, Any]:
        """One frame (global ``index``) as a dict of arrays / strings."""
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise TypeError(f"index must be an int, got {type(index).__name__}")
        if index < 0:
            index += self.num_frames
        d = self.frames([index])
        return {k: (v[0] if v.dtype == object else v[0]) for k, v in d.items()}

    def check(self) -> WamDataset:
        """Load and validate every episode and feature (decoding images); returns self.

        First every column of every row group of every data file is read with its page
        checksums verified (columns no feature declares too), so a flipped bit anywhere is a
        :class:`DatasetFileError` naming the file, episode and feature; then every episode
        is decoded and validated as :meth:`episode` does."""
        for fk in sorted(self._file_start):
            self._check_file(fk)
        visual = [k for k, s in self.features.items() if s.is_video]
        ks = [k for k in self.features if k not in visual] + [keys.TASK]
        for i in range(self.num_episodes):
            self.episode(i, ks)
        return self

    def _check_file(self, fk: tuple[int, int]) -> None:
        """Read every column of data file ``fk`` row group by row group, checksums verified."""
        path = self._safe(self.data_path.format(chunk_index=fk[0], file_index=fk[1]), "data file")
        try:
            pf = pq.ParquetFile(path, page_checksum_verification=True)
        except (OSError, pa.ArrowException, UnicodeDecodeError):
            return  # missing or unreadable as a whole: the episode pass reports it, naming the episode
        with pf:
            names = pf.schema_arrow.names
            row = self._file_start[fk]
            for g in range(pf.metadata.num_row_groups):
                n = pf.metadata.row_group(g).num_rows
                try:
                    pf.read_row_group(g, columns=names)
                except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:
                    bad = self._corrupt_column(pf, [g], names)
                    ep = int(self.episode_of(row)) if 0 <= row < self.num_frames else None
                    raise DatasetFileError(
                        f"cannot read parquet (a page fails its checksum, or is truncated or corrupt): {exc}",
                        file=path, episode=ep, feature=None if bad is None else self._from_stored.get(bad, bad),
                    ) from None
                row += n

    # ------------------------------------------------------------------ pickling (workers)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = OrderedDict()
        state["_cache_used"] = 0
        return state
