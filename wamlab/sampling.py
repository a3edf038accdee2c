"""Data order of a training run as a function of the step.

A :class:`StepSampler` maps ``(step, global_batch_size)`` to the dataset indices of that
step's global batch, so a resumed run sees exactly the batches of an uninterrupted one.
:class:`EpochSampler` is the default (shuffled epochs); :class:`RankBatches` hands each
process of a distributed run its share of every global batch.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from wamlab.errors import ConfigError
from wamlab.rng import mix_seed

__all__ = ["EpochSampler", "RankBatches", "StepSampler"]

log = logging.getLogger("wamlab.train")


@runtime_checkable
class StepSampler(Protocol):
    """Data order as a function of the step: ``batch_indices(step, global_batch_size)``.

    ``state_dict()`` / ``load_state_dict()`` are saved in / restored from checkpoints.
    """

    def batch_indices(self, step: int, batch_size: int) -> Sequence[int]: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


class EpochSampler:
    """Shuffled epochs: epoch ``e`` is ``randperm(n)`` from a generator seeded by
    ``mix_seed(seed, e)``; step ``s`` takes global batch ``s mod (n // B)`` of epoch
    ``s // (n // B)`` (the last ``n mod B`` indices of each epoch are dropped)."""

    def __init__(self, n: int, seed: int = 0, shuffle: bool = True) -> None:
        if n < 1:
            raise ConfigError(f"EpochSampler: dataset is empty (n={n})")
        self.n, self.seed, self.shuffle = int(n), int(seed), bool(shuffle)
        self._epoch: int | None = None
        self._perm: Tensor | None = None

    def _permutation(self, epoch: int) -> Tensor:
        if epoch != self._epoch:
            if self.shuffle:
                g = torch.Generator().manual_seed(mix_seed(self.seed, epoch))
                self._perm = torch.randperm(self.n, generator=g)
            else:
                self._perm = torch.arange(self.n)
            self._epoch = epoch
        return self._perm

    def batches_per_epoch(self, batch_size: int) -> int:
        return self.n // batch_size

    def batch_indices(self, step: int, batch_size: int) -> list[int]:
        per_epoch = self.batches_per_epoch(batch_size)
        if per_epoch < 1:
            raise ConfigError(
                f"dataset has {self.n} samples, fewer than one global batch of {batch_size}"
            )
        epoch, i = divmod(step, per_epoch)
        return self._permutation(epoch)[i * batch_size : (i + 1) * batch_size].tolist()

    def state_dict(self) -> dict[str, Any]:
        return {"kind": "EpochSampler", "n": self.n, "seed": self.seed, "shuffle": self.shuffle}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != "EpochSampler":
            log.warning("checkpoint sampler state is %r, not EpochSampler; data order may differ", state.get("kind"))
            return
        if state.get("n") != self.n:
            log.warning("dataset size changed since the checkpoint (%s -> %s): the data order differs "
                        "from the original run", state.get("n"), self.n)
        if (state.get("seed"), state.get("shuffle")) != (self.seed, self.shuffle):
            log.warning("sampler seed/shuffle changed since the checkpoint: the data order differs")


class RankBatches(torch.utils.data.Sampler):
    """Batch sampler for DataLoader: this rank's share of the global batch of each step."""

    def __init__(self, sampler: StepSampler, start: int, stop: int, batch_size: int, rank: int, world: int) -> None:
        self.sampler, self.start, self.stop = sampler, start, stop
        self.batch_size, self.rank, self.world = batch_size, rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        global_batch = self.batch_size * self.world
        for step in range(self.start, self.stop):
            idx = list(self.sampler.batch_indices(step, global_batch))
            if len(idx) != global_batch:
                raise ValueError(f"sampler gave {len(idx)} indices for step {step}, expected {global_batch}")
            yield idx[self.rank :: self.world]
