"""Errors of ``wamlab.data``: every one is a :class:`DatasetError` (a ``ValueError`` and a
:class:`wamlab.errors.WamlabError`; ``DatasetError`` *is* ``wamlab.errors.DatasetError``).

Each error names *where* the problem is: the file, the episode, the feature and the
frame, as far as they are known, at the start of its message, e.g.::

    /data/ds/data/chunk-000/file-000.parquet: episode 3: feature 'action': frame 17: NaN

and keeps them as attributes (``file``, ``episode``, ``feature``, ``frame``) so tests and
tools can check them without parsing text.
"""

from __future__ import annotations

from wamlab import errors as _errors

__all__ = [
    "DatasetError",
    "DatasetFileError",
    "DatasetFileNotFoundError",
    "EpisodeIndexError",
    "FeatureError",
    "InfoError",
    "MissingStatsError",
    "NonFiniteError",
    "OutOfRangeError",
    "StagingError",
    "StatsError",
    "TimestampError",
    "UnsafePathError",
    "UnsupportedFeatureError",
]


DatasetError = _errors.DatasetError  # one class: wamlab.errors.DatasetError (a WamlabError)


class InfoError(DatasetError):
    """``meta/info.json`` (or another metadata file) is missing fields or inconsistent."""


class UnsafePathError(DatasetError):
    """A path template or file would resolve outside the dataset's root."""


class DatasetFileError(DatasetError):
    """A file of the dataset cannot be read (truncated, corrupt, wrong columns)."""


class DatasetFileNotFoundError(DatasetFileError, FileNotFoundError):
    """A file the metadata points to does not exist."""


class FeatureError(DatasetError):
    """A feature's values disagree with its spec (shape, dtype, missing column)."""


class NonFiniteError(FeatureError):
    """NaN or infinity in a float feature that must be finite (e.g. ``action``)."""


class EpisodeIndexError(DatasetError):
    """Episode indices have a gap, or the global ``index`` is not contiguous."""


class TimestampError(DatasetError):
    """``timestamp`` differs from ``frame_index / fps`` (or ``frame_index`` is not 0..T-1)."""


class UnsupportedFeatureError(DatasetError):
    """A feature type that this installation cannot write or read (e.g. mp4 ``video``)."""


class StagingError(DatasetError):
    """The writer's staging area disagrees with the request (duplicate episode, other config)."""


class OutOfRangeError(DatasetError, IndexError):
    """An episode, frame or sample index outside the dataset (an ``IndexError`` too)."""


class StatsError(DatasetError):
    """Normalisation statistics are missing, incomplete or not finite."""


class MissingStatsError(StatsError, KeyError):
    """No statistics for a key (or a statistic a mode needs) (a ``KeyError`` too)."""
