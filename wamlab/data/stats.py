"""Normalization statistics: per-feature min, max, mean, std, count and quantiles.

Layout (``meta/stats.json``, and the ``stats/<feature>/<stat>`` columns of the episodes
table) follows LeRobot v3: ``{feature: {stat: nested list}}`` with stats

    min, max, mean, std, count, q01, q10, q50, q90, q99

* **Numeric features** (float, int, bool as 0/1): reduced over frames, so each stat
  has the feature's per-frame shape (``[1]`` for scalars); ``count`` is ``[n_frames]``.
  ``std`` is the population std (``ddof = 0``, as ``np.std``). Features declared with
  ``allow_nan`` use the NaN-ignoring reductions; a stat that is NaN is stored as
  ``null``.
* **Images** (RGB): per channel, shape ``[3, 1, 1]``, of pixel values scaled to
  ``[0, 1]`` (``uint8 / 255``). Depth images: ``[1, 1, 1]`` in **metres**
  (``mm / 1000``), matching what :mod:`wamlab.data.windows` returns. The pixels are all
  pixels of a deterministic frame subsample: the frames :func:`image_sample_indices`
  picks (evenly spaced, ``min(T, max(100, T**0.75))`` of them, at most 10,000 per
  episode). Image stats are computed from per-channel histograms of the integer pixel
  values (256 or 65,536 bins), so they equal ``np.min/max/mean/std/quantile`` of those
  pixels (up to float rounding) and aggregate exactly, quantiles included.
  ``count`` is the number of frames sampled.
* Strings have no stats.

**Aggregation** (:func:`aggregate_stats`, many episodes -> one dataset): min, max and
count are exact; mean and std are exact up to float rounding, by the parallel-variance
formula ``var = sum_i n_i (var_i + (mean_i - mean)^2) / sum_i n_i``. Quantiles cannot be
aggregated exactly from per-episode quantiles; :func:`aggregate_stats` gives their
count-weighted mean (an approximation). :meth:`DatasetWriter.finalize
<wamlab.data.writer.DatasetWriter.finalize>` therefore *recomputes* the dataset's
quantiles from the data with :class:`QuantileAccumulator`: exact (``np.quantile``,
linear interpolation) when a numeric feature has at most :data:`QUANTILE_BUDGET` values
in all, else from every ``k``-th frame (``k`` the smallest stride that fits the budget);
image quantiles are always exact (summed histograms).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from wamlab.data.errors import StatsError
from wamlab.data.features import FeatureSpec

__all__ = [
    "QUANTILES",
    "QUANTILE_BUDGET",
    "STATS",
    "QuantileAccumulator",
    "aggregate_stats",
    "feature_stats",
    "image_histograms",
    "image_sample_indices",
    "stats_from_json",
    "stats_to_json",
]

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
BASIC = ("min", "max", "mean", "std", "count")
STATS = BASIC + tuple(QUANTILES)
QUANTILE_BUDGET = 2**24
"""Values per feature up to which finalize computes exact quantiles from the data."""

Stats = dict[str, np.ndarray]


def image_sample_indices(length: int) -> np.ndarray:
    """Frames used for image stats: evenly spaced, ``min(T, max(100, T**0.75))`` (<= 10,000)."""
    if length <= 0:
        return np.zeros(0, dtype=np.int64)
    n = min(length, max(100, min(int(length**0.75), 10_000)))
    return np.unique(np.round(np.linspace(0, length - 1, n)).astype(np.int64))


def image_histograms(frames: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    """Per-channel histograms ``[C, bins]`` (int64) of uint8 RGB / uint16 depth frames."""
    f = np.asarray(frames)
    if spec.is_depth:
        return np.bincount(f.reshape(-1).astype(np.int64), minlength=65536)[None].astype(np.int64)
    px = f.reshape(-1, 3)
    return np.stack([np.bincount(px[:, c], minlength=256) for c in range(3)]).astype(np.int64)


def _image_scale(spec: FeatureSpec) -> float:
    return 1000.0 if spec.is_depth else 255.0


def _hist_quantiles(hist: np.ndarray, qs: list[float]) -> np.ndarray:
    """``np.quantile`` (linear method) of the values a histogram counts: ``[len(qs), C]``."""
    out = np.empty((len(qs), hist.shape[0]), dtype=np.float64)
    for c, h in enumerate(hist):
        cum = np.cumsum(h)
        n = int(cum[-1])
        for i, q in enumerate(qs):
            pos = q * (n - 1)
            lo = math.floor(pos)
            hi = min(lo + 1, n - 1)
            v_lo = float(np.searchsorted(cum, lo, side="right"))
            v_hi = float(np.searchsorted(cum, hi, side="right"))
            out[i, c] = v_lo + (v_hi - v_lo) * (pos - lo)
    return out


def _hist_stats(hist: np.ndarray, spec: FeatureSpec) -> dict[str, np.ndarray]:
    scale = _image_scale(spec)
    values = np.arange(hist.shape[1], dtype=np.float64)
    n = hist.sum(axis=1).astype(np.float64)
    mean = (hist * values).sum(axis=1) / n
    var = (hist * (values[None] - mean[:, None]) ** 2).sum(axis=1) / n
    nz = hist > 0
    mn = np.argmax(nz, axis=1).astype(np.float64)
    mx = (hist.shape[1] - 1 - np.argmax(nz[:, ::-1], axis=1)).astype(np.float64)
    out = {"min": mn / scale, "max": mx / scale, "mean": mean / scale, "std": np.sqrt(var) / scale}
    qs = _hist_quantiles(hist, list(QUANTILES.values())) / scale
    for i, name in enumerate(QUANTILES):
        out[name] = qs[i]
    return out


def _rows(values: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    """Values -> ``[N, D]`` float64 rows (frames x flattened feature)."""
    v = np.asarray(values)
    return v.reshape(v.shape[0], -1).astype(np.float64)


def _out_shape(spec: FeatureSpec) -> tuple[int, ...]:
    if spec.is_image:
        return (1 if spec.is_depth else 3, 1, 1)
    return spec.shape


def feature_stats(values: np.ndarray, spec: FeatureSpec, *, sampled: bool = False) -> Stats:
    """Stats of one feature over frames.

    Args:
        values: numeric ``[T, *shape]`` (or ``[T]`` for scalars); for images the decoded
            frames ``[S, H, W(, 3)]`` (uint8 RGB / uint16 depth). Unless ``sampled``,
            image frames are subsampled here with :func:`image_sample_indices`.
        spec: the feature's spec.
        sampled: images only: ``values`` are already the sampled frames.
    """
    if spec.is_string or spec.is_video:
        raise StatsError(f"no stats for dtype {spec.dtype}")
    shape = _out_shape(spec)
    if spec.is_image:
        frames = np.asarray(values)
        if not sampled:
            frames = frames[image_sample_indices(len(frames))]
        if len(frames) == 0:
            raise StatsError("stats of zero frames")
        st = _hist_stats(image_histograms(frames, spec), spec)
        result = {k: np.asarray(v, np.float64).reshape(shape) for k, v in st.items()}
        result["count"] = np.array([len(frames)], dtype=np.int64)
        return {k: result[k] for k in STATS}
    rows = _rows(values, spec)
    n = rows.shape[0]
    if n == 0:
        raise StatsError("stats of zero frames")
    nan = spec.allow_nan
    mn, mx, mean, std = (np.nanmin, np.nanmax, np.nanmean, np.nanstd) if nan else (
        np.min, np.max, np.mean, np.std)
    with np.errstate(all="ignore"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = {"min": mn(rows, axis=0), "max": mx(rows, axis=0), "mean": mean(rows, axis=0),
                   "std": std(rows, axis=0)}
            qf = np.nanquantile if nan else np.quantile
            qs = qf(rows, list(QUANTILES.values()), axis=0)
    for i, name in enumerate(QUANTILES):
        out[name] = qs[i]
    result = {k: np.asarray(v, dtype=np.float64).reshape(shape) for k, v in out.items()}
    result["count"] = np.array([n], dtype=np.int64)
    return {k: result[k] for k in STATS}


def aggregate_stats(stats_list: Iterable[Mapping[str, Mapping[str, Any]]]) -> dict[str, Stats]:
    """Combine stats of disjoint parts (episodes) into the stats of their union.

    Exact for min/max/count and (parallel-variance formula) mean/std; quantiles are the
    count-weighted mean of the parts' quantiles (an approximation, see module doc).
    Features missing from a part are aggregated over the parts that have them.
    """
    stats_list = [{k: {s: np.asarray(v) for s, v in d.items()} for k, d in part.items()}
                  for part in stats_list]
    features: list[str] = []
    for part in stats_list:
        features.extend(k for k in part if k not in features)
    out: dict[str, Stats] = {}
    for key in features:
        parts = [p[key] for p in stats_list if key in p]
        counts = np.array([float(np.asarray(p["count"]).reshape(-1)[0]) for p in parts])
        total = counts.sum()
        if total <= 0:
            raise StatsError(f"feature {key!r}: total count is zero")
        means = np.stack([np.asarray(p["mean"], np.float64) for p in parts])
        var = np.stack([np.asarray(p["std"], np.float64) ** 2 for p in parts])
        w = counts.reshape((-1,) + (1,) * (means.ndim - 1))
        mean = (means * w).sum(axis=0) / total
        variance = ((var + (means - mean) ** 2) * w).sum(axis=0) / total
        agg: Stats = {
            "min": np.min(np.stack([np.asarray(p["min"], np.float64) for p in parts]), axis=0),
            "max": np.max(np.stack([np.asarray(p["max"], np.float64) for p in parts]), axis=0),
            "mean": mean,
            "std": np.sqrt(np.maximum(variance, 0.0)),
            "count": np.array([int(total)], dtype=np.int64),
        }
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([np.asarray(p[q], np.float64) for p in parts]) * w).sum(axis=0) / total
        out[key] = agg
    return out


class QuantileAccumulator:
    """Collects a feature's values across episodes to compute dataset quantiles.

    Numeric features: ``stride`` keeps every ``stride``-th row of each added block (1:
    exact); :meth:`stride_for` picks the stride that fits :data:`QUANTILE_BUDGET`.
    Images: per-channel histograms are summed, which is exact at any size.
    """

    def __init__(self, spec: FeatureSpec, stride: int = 1):
        self.spec = spec
        self.stride = max(1, int(stride))
        self._parts: list[np.ndarray] = []
        self._hist: np.ndarray | None = None

    @staticmethod
    def stride_for(total_rows: int, row_size: int, budget: int = QUANTILE_BUDGET) -> int:
        return max(1, math.ceil(total_rows * row_size / budget))

    def add(self, values: np.ndarray) -> None:
        """Numeric values ``[T, ...]``, or (images) the sampled frames ``[S, H, W(, 3)]``."""
        if self.spec.is_image:
            h = image_histograms(values, self.spec)
            self._hist = h if self._hist is None else self._hist + h
            return
        rows = _rows(values, self.spec)
        self._parts.append(np.ascontiguousarray(rows[:: self.stride], dtype=np.float64))

    def quantiles(self) -> Stats:
        shape = _out_shape(self.spec)
        if self.spec.is_image:
            qs = _hist_quantiles(self._hist, list(QUANTILES.values())) / _image_scale(self.spec)
        else:
            rows = np.concatenate(self._parts, axis=0)
            qf = np.nanquantile if self.spec.allow_nan else np.quantile
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                qs = qf(rows, list(QUANTILES.values()), axis=0)
        return {name: np.asarray(qs[i], np.float64).reshape(shape) for i, name in enumerate(QUANTILES)}


def _to_list(v: np.ndarray) -> Any:
    a = np.asarray(v)
    if a.dtype.kind == "f":
        obj = a.astype(np.float64).tolist()
        return _nan_to_none(obj)
    return a.tolist()


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, list):
        return [_nan_to_none(x) for x in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def stats_to_json(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Arrays -> nested lists (NaN/inf -> null), in :data:`STATS` order."""
    out: dict[str, dict[str, Any]] = {}
    for key, d in stats.items():
        ordered = [s for s in STATS if s in d] + [s for s in d if s not in STATS]
        out[key] = {s: _to_list(d[s]) for s in ordered}
    return out


def stats_from_json(d: Mapping[str, Mapping[str, Any]]) -> dict[str, Stats]:
    """Nested lists -> arrays (``count`` int64, the rest float64; null -> NaN)."""
    out: dict[str, Stats] = {}
    for key, sd in d.items():
        if not isinstance(sd, Mapping):
            raise StatsError(f"stats of feature {key!r} must be an object")
        out[key] = {}
        for s, v in sd.items():
            if s == "count":
                out[key][s] = np.asarray(v, dtype=np.int64).reshape(-1)
            else:
                out[key][s] = np.asarray(_none_to_nan(v), dtype=np.float64)
    return out


def _none_to_nan(obj: Any) -> Any:
    if isinstance(obj, list):
        return [_none_to_nan(x) for x in obj]
    return float("nan") if obj is None else obj
