"""wamlab's exception hierarchy: every error wamlab raises on bad input is a :class:`WamlabError`.

::

    WamlabError
    ├── DatasetError (ValueError)          a dataset, or the input for one (wamlab.data.errors
    │                                      holds its subclasses, e.g. OutOfRangeError (IndexError),
    │                                      MissingStatsError (KeyError), DatasetFileNotFoundError
    │                                      (FileNotFoundError); attributes file / episode /
    │                                      feature / frame)
    ├── CheckpointError (ValueError)       a checkpoint or JSON file
    │   ├── CheckpointNotFoundError (FileNotFoundError)
    │   └── CorruptFileError               exists but cannot be parsed / is not what it claims
    │       └── ConfigFileError (ConfigError)  a config file holds an unknown or invalid field
    ├── ConfigError (ValueError)           a config value, command-line argument or override
    ├── SimError (ValueError)              an action or request the simulator cannot take
    │   └── SimStateError (RuntimeError)   the env is in the wrong state (step before reset,
    │                                      after a divergence)
    ├── PolicyInputError (ValueError)      a batch / observation given to a policy
    │   └── MissingKeyError (KeyError)     ... lacks a key the policy needs
    ├── ViewerError (RuntimeError)         a live viewer (meshcat, Rerun) failed
    ├── OutputBusyError (RuntimeError)     another run holds the output folder's lock
    │                                      (wamlab.lock; names its PID and command)
    ├── EncoderNotTrainedError (FileNotFoundError)  a frozen encoder is not built (wamlab.encoders.registry)
    └── TrainingError (RuntimeError)       training diverged (non-finite loss; names the data)

Each subclass also derives from the builtin exception that wamlab raised before the
hierarchy existed (in brackets), so ``except ValueError`` / ``pytest.raises(KeyError)``
keep working. Messages name the file, episode, feature, key or argument at fault, first.
``wamlab`` (the CLI) prints a ``WamlabError`` as one line without a traceback (``--debug``
shows it) and exits with status 2.

Through ``gymnasium.make`` wamlab's errors come through: the ``wamlab/<Task>-v0`` ids are
registered with ``order_enforce=False`` (the env enforces the order itself), so a ``step``
before ``reset`` raises :class:`SimStateError`, not gymnasium's ``ResetNeeded``. An unknown
``reset`` option, or a ``world_seed`` option that is not an integer, is a :class:`ConfigError`.
"""

from __future__ import annotations

import os

__all__ = [
    "CheckpointError",
    "CheckpointNotFoundError",
    "ConfigError",
    "ConfigFileError",
    "CorruptFileError",
    "DatasetError",
    "MissingKeyError",
    "OutputBusyError",
    "PolicyInputError",
    "SimError",
    "SimStateError",
    "TrainingError",
    "ViewerError",
    "WamlabError",
]


class WamlabError(Exception):
    """Base class of every error wamlab raises on bad input, files or state."""

    def __str__(self) -> str:
        # KeyError would repr() its message ("'...'"); every wamlab error reads as text
        if len(self.args) == 1 and isinstance(self.args[0], str):
            return self.args[0]
        return super().__str__()


class DatasetError(WamlabError, ValueError):
    """A dataset (or the input for one) is invalid.

    Args:
        message: what is wrong.
        file, episode, feature, frame: where, each optional; they prefix the message,
            e.g. ``/data/ds/data/chunk-000/file-000.parquet: episode 3: feature 'action':
            frame 17: NaN``, and are kept as attributes of the same names (``reason`` is
            the bare message).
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


class CheckpointError(WamlabError, ValueError):
    """A checkpoint (or a JSON file wamlab reads) is missing, corrupt or does not fit."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """A checkpoint or JSON file (named in the message) does not exist."""


class CorruptFileError(CheckpointError):
    """A file (named in the message) exists but cannot be parsed."""


class ConfigError(WamlabError, ValueError):
    """A config field, command-line argument or ``--set`` override is invalid (named first)."""


class ConfigFileError(CorruptFileError, ConfigError):
    """A config file (e.g. a checkpoint's ``config.json``, named first) holds an unknown or
    invalid field."""


class SimError(WamlabError, ValueError):
    """The simulator cannot take this action / request (wrong shape, NaN, unknown name)."""


class SimStateError(SimError, RuntimeError):
    """The env is in a state where the call is not allowed (step before reset, after divergence)."""


class PolicyInputError(WamlabError, ValueError):
    """A batch or observation given to a policy has a wrong shape, dtype or value (key named)."""


class MissingKeyError(PolicyInputError, KeyError):
    """A batch or observation lacks a key the policy needs (named, with the keys it has)."""


class ViewerError(WamlabError, RuntimeError):
    """A live viewer (meshcat server, Rerun viewer) could not be started or reached."""


class OutputBusyError(WamlabError, RuntimeError):
    """Another run holds the lock of the output folder or file (its PID and command named)."""


class TrainingError(WamlabError, RuntimeError):
    """Training cannot go on (a non-finite loss or metric); names the step and the dataset."""
