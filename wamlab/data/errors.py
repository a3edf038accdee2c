"""Errors of ``wamlab.data``: every one is a :class:`DatasetError` (a ``ValueError``).

Each error names *where* the problem is: the file, the episode, the feature and the
frame, as far as they are known, at the start of its message, e.g.::

    /data/ds/data/chunk-000/file-000.parquet: episode 3: feature 'action': frame 17: NaN

and keeps them as attributes (``file``, ``episode``, ``feature``, ``frame``) so tests and
tools can check them without parsing text.
"""

from __future__ import annotations

import os

__all__ = [
    "DatasetError",
    "DatasetFileError",
    "DatasetFileNotFoundError",
    "EpisodeIndexError",
    "FeatureError",
    "InfoError",
    "NonFiniteError",
    "StagingError",
    "TimestampError",
    "UnsafePathError",
    "UnsupportedFeatureError",
]


class DatasetError(ValueError):
    """Base class: a dataset (or the input for one) is invalid.

    Args:
        message: what is wrong.
        file, episode, feature, frame: where, each optional; they prefix the message.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | os.PathLike | None = None,
        episode: int | None = None,
        feature: str | None = None,
        frame: int | None = None,
    ):
        self.file = os.fspath(file) if file is not None else None
        self.episode = episode
        self.feature = feature
        self.frame = frame
        self.reason = message
        parts = []
        if self.file is not None:
            parts.append(self.file)
        if episode is not None:
            parts.append(f"episode {episode}")
        if feature is not None:
            parts.append(f"feature {feature!r}")
        if frame is not None:
            parts.append(f"frame {frame}")
        parts.append(message)
        super().__init__(": ".join(parts))

    def __reduce__(self):  # picklable across DataLoader workers
        return (
            _rebuild,
            (type(self), self.reason, self.file, self.episode, self.feature, self.frame),
        )


def _rebuild(cls, reason, file, episode, feature, frame):
    return cls(reason, file=file, episode=episode, feature=feature, frame=frame)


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
