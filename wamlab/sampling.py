"""Data order of a training run as a function of the step.

A :class:`StepSampler` maps ``(step, global_batch_size)`` to the dataset indices of that
step's global batch, so a resumed run sees exactly the batches of an uninterrupted one.
:class:`EpochSampler` is the default (shuffled epochs); :class:`MixtureSampler` fills
every batch with a fixed number of samples of each of several sources (consecutive index
ranges of one dataset); :class:`RankBatches` hands each process of a distributed run its
share of every global batch.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from wamlab.errors import ConfigError
from wamlab.rng import mix_seed

__all__ = ["EpochSampler", "MixtureSampler", "RankBatches", "StepSampler"]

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


class MixtureSampler:
    """Batches with a fixed number of samples from each source.

    The dataset holds the sources one after the other: source ``k`` is the index range
    ``[sizes[0] + ... + sizes[k-1], ... + sizes[k])``. A global batch of ``B`` samples
    takes ``round(shares[k] * B)`` samples of every source ``k >= 1`` and the rest from
    source 0, in source order. Each source is read as an endless stream of shuffled
    epochs (epoch ``e`` of source ``k`` is ``randperm(sizes[k])`` from a generator seeded
    by ``mix_seed(seed, k, e)``); step ``s`` takes stream positions ``s * c, ..., s * c +
    c - 1`` for the source's count ``c``. Nothing is dropped at an epoch's end, so a
    source may be smaller than its count. Like :class:`EpochSampler` the batch of a step
    depends on ``(seed, step)`` only.
    """

    def __init__(self, sizes: Sequence[int], shares: Sequence[float], seed: int = 0) -> None:
        if len(sizes) != len(shares) or not sizes:
            raise ConfigError(f"MixtureSampler: needs one share per source, got sizes {list(sizes)} "
                              f"and shares {list(shares)}")
        if any(int(n) < 1 for n in sizes):
            raise ConfigError(f"MixtureSampler: every source needs a sample, got sizes {list(sizes)}")
        if any(not 0 <= float(f) <= 1 for f in shares):
            raise ConfigError(f"MixtureSampler: shares must lie in [0, 1], got {list(shares)}")
        self.sizes = [int(n) for n in sizes]
        self.shares = [float(f) for f in shares]
        self.seed = int(seed)
        self.offsets = [sum(self.sizes[:k]) for k in range(len(self.sizes))]
        self._perms: dict[tuple[int, int], Tensor] = {}

    def counts(self, batch_size: int) -> list[int]:
        """Samples of each source in a global batch of ``batch_size``."""
        rest = [round(f * batch_size) for f in self.shares[1:]]
        if sum(rest) > batch_size:
            raise ConfigError(f"MixtureSampler: shares {self.shares} ask for more than a batch of {batch_size}")
        return [batch_size - sum(rest), *rest]

    def _permutation(self, source: int, epoch: int) -> Tensor:
        key = (source, epoch)
        if key not in self._perms:
            if len(self._perms) >= 4 * len(self.sizes):  # only the epochs of the current steps are needed
                self._perms.clear()
            g = torch.Generator().manual_seed(mix_seed(self.seed, source, epoch))
            self._perms[key] = torch.randperm(self.sizes[source], generator=g)
        return self._perms[key]

    def batch_indices(self, step: int, batch_size: int) -> list[int]:
        out: list[int] = []
        for source, count in enumerate(self.counts(batch_size)):
            n = self.sizes[source]
            for position in range(step * count, (step + 1) * count):
                epoch, i = divmod(position, n)
                out.append(self.offsets[source] + int(self._permutation(source, epoch)[i]))
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"kind": "MixtureSampler", "sizes": self.sizes, "shares": self.shares, "seed": self.seed}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != "MixtureSampler":
            log.warning("checkpoint sampler state is %r, not MixtureSampler; data order may differ", state.get("kind"))
            return
        if (list(state.get("sizes", [])), list(state.get("shares", [])), state.get("seed")) != (
                self.sizes, self.shares, self.seed):
            log.warning("sampler sources, shares or seed changed since the checkpoint: the data order differs")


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
