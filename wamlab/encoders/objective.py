"""The training objectives of the frozen encoders, as modules :func:`wamlab.train.train` drives.

Each encoder module defines one :class:`EncoderObjective` (``semantic.DinoObjective``,
``reconstruction.AutoencoderObjective``, ``geometry.GeometryObjective``): an ``nn.Module``
that holds the networks being trained and implements the loop's training contract:

* ``forward(batch) -> (loss, metrics)``: the loss of one batch of frames (a dict of
  tensors from :class:`FrameDataset`, on the training device). Random augmentation
  draws from torch's global RNG, which the loop seeds from ``TrainConfig.seed`` and
  saves in its checkpoints, so a resumed run draws what an uninterrupted one draws.
* ``name`` (the encoder's registry name) and ``config`` (the encoder's config
  dataclass, whose ``to_dict()`` the checkpoints record).
* optionally ``after_step(step)`` and ``no_weight_decay()`` (see :mod:`wamlab.train`).

and, for :func:`wamlab.encoders.registry.train_encoder`:

* ``corpus_tensors(corpus, config) -> dict[str, Tensor]`` (static): what the objective
  trains on and evaluates with, taken from a :class:`~wamlab.encoders.frames.FrameCorpus`;
* ``training_data(tensors) -> (dataset, sampler or None)``: the map-style dataset the
  loop samples (and a :class:`wamlab.sampling.StepSampler` when the default shuffled
  epochs do not fit);
* ``train_config(**settings) -> TrainConfig``: the encoder config's optimisation fields
  (steps, batch size, lr, final lr, warm-up, weight decay, gradient clip, seed) as loop
  settings, ``settings`` (output folder, device, logging) added;
* ``fit(tensors, **settings) -> wamlab.train.TrainResult``: the loop run on those;
* ``encoder``: the module the registry exports and freezes;
* ``finalize(tensors, eval_tensors) -> metrics``: set-up after training (e.g. a latent
  normalisation) and the sanity metrics saved with the checkpoint.

The networks are built under ``torch.manual_seed(config.seed)`` inside a forked RNG, so
the initial weights depend on the config alone and the caller's RNG is left as it was.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from wamlab.sampling import StepSampler
from wamlab.train import TrainConfig, TrainResult, train

__all__ = ["EncoderObjective", "FrameDataset", "config_to_dict"]


def config_to_dict(config: Any) -> dict[str, Any]:
    """The fields of an encoder config dataclass as a JSON-able dict (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


class FrameDataset(torch.utils.data.Dataset):
    """Sample ``i`` is ``{key: tensors[key][i]}`` over tensors that share their first dimension."""

    def __init__(self, tensors: Mapping[str, Tensor]) -> None:
        lengths = {key: int(t.shape[0]) for key, t in tensors.items()}
        if not lengths or len(set(lengths.values())) != 1:
            raise ValueError(f"FrameDataset needs tensors of one length, got lengths {lengths}")
        self.tensors = dict(tensors)
        self.length = next(iter(lengths.values()))

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        return {key: t[index] for key, t in self.tensors.items()}


class EncoderObjective(nn.Module):
    """Base of the encoder objectives (see the module docstring).

    Subclasses set ``name`` and ``sample_keys`` (the tensors of :meth:`corpus_tensors`
    that make up a training sample) and implement ``forward``, ``encoder``,
    ``corpus_tensors`` and ``finalize``.
    """

    name: ClassVar[str] = "encoder"
    sample_keys: ClassVar[tuple[str, ...]] = ("images",)

    def __init__(self, config: Any) -> None:
        super().__init__()
        self.config = config

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @property
    def encoder(self) -> nn.Module:
        raise NotImplementedError

    def warmup_steps(self) -> int:
        """Linear learning-rate warm-up steps (the config's ``warmup_steps``)."""
        return int(self.config.warmup_steps)

    def training_data(self, tensors: Mapping[str, Tensor]) -> tuple[torch.utils.data.Dataset, StepSampler | None]:
        """The samples of ``sample_keys``, in the loop's default shuffled epochs."""
        return FrameDataset({key: tensors[key] for key in self.sample_keys}), None

    def train_config(self, **settings: Any) -> TrainConfig:
        """The loop settings of this encoder's config: AdamW with ``lr``, ``weight_decay``
        and ``grad_clip``; linear warm-up over :meth:`warmup_steps`, then cosine to
        ``min_lr`` at step ``steps``; ``batch_size`` and ``seed``; fp32 (no autocast), no
        validation, one process (under ``torchrun`` too: each process builds its own
        encoders before the distributed run). ``settings`` sets any other
        :class:`TrainConfig` field."""
        c = self.config
        fields: dict[str, Any] = dict(
            steps=c.steps, batch_size=c.batch_size, lr=c.lr, weight_decay=c.weight_decay,
            warmup_steps=self.warmup_steps(), schedule="cosine", min_lr_ratio=c.min_lr / c.lr,
            grad_clip=c.grad_clip, seed=c.seed, amp=False, eval_every=0, patience=None, distributed=False,
        )  # fmt: skip
        fields.update(settings)
        return TrainConfig(**fields)

    def fit(self, tensors: Mapping[str, Tensor], *, resume: bool = True, **settings: Any) -> TrainResult:
        """Train on ``tensors`` (what :meth:`corpus_tensors` gives) with :func:`wamlab.train.train`:
        :meth:`training_data`, :meth:`train_config` with ``settings``; ``resume`` as there."""
        dataset, sampler = self.training_data(tensors)
        return train(self, dataset, self.train_config(**settings), sampler=sampler, resume=resume)
