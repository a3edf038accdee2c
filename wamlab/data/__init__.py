"""Datasets in the LeRobot v3 layout: write, read, window, mix, normalize.

* :mod:`wamlab.data.features` — :class:`FeatureSpec`, dtypes and their parquet storage;
* :mod:`wamlab.data.writer` — :class:`DatasetWriter` (staged, resumable, atomic finalize);
* :mod:`wamlab.data.reader` — :class:`WamDataset` (lazy, validated, ``key_map``);
* :mod:`wamlab.data.stats` — per-feature stats and their aggregation;
* :mod:`wamlab.data.windows` — :class:`WindowDataset`, :class:`MixedDataset`,
  :func:`mixed_sampler`, :func:`collate`;
* :mod:`wamlab.data.normalize` — :class:`Normalizer`;
* :mod:`wamlab.data.errors` — :class:`DatasetError` and its subclasses.
"""

from wamlab.data.errors import (
    DatasetError,
    DatasetFileError,
    DatasetFileNotFoundError,
    EpisodeIndexError,
    FeatureError,
    InfoError,
    NonFiniteError,
    StagingError,
    TimestampError,
    UnsafePathError,
    UnsupportedFeatureError,
)
from wamlab.data.features import DEFAULT_FEATURES, FeatureSpec, wamlab_features
from wamlab.data.normalize import Normalizer
from wamlab.data.reader import WamDataset
from wamlab.data.stats import aggregate_stats, feature_stats
from wamlab.data.windows import MixedDataset, WindowDataset, collate, mixed_sampler
from wamlab.data.writer import DatasetWriter

__all__ = [
    "DEFAULT_FEATURES",
    "DatasetError",
    "DatasetFileError",
    "DatasetFileNotFoundError",
    "DatasetWriter",
    "EpisodeIndexError",
    "FeatureError",
    "FeatureSpec",
    "InfoError",
    "MixedDataset",
    "NonFiniteError",
    "Normalizer",
    "StagingError",
    "TimestampError",
    "UnsafePathError",
    "UnsupportedFeatureError",
    "WamDataset",
    "WindowDataset",
    "aggregate_stats",
    "collate",
    "feature_stats",
    "mixed_sampler",
    "wamlab_features",
]
