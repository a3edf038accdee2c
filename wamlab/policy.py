"""The policy API every wamlab model and baseline implements (DESIGN.md, "Policy API").

A policy is an ``nn.Module`` built from a :class:`PolicyConfig` dataclass:

* ``forward(batch) -> (loss, metrics)``: the training objective on a batch of LeRobot
  keys (``observation.state``, ``observation.images.<camera>``, ``action`` [B, H, A],
  ``action_is_pad`` [B, H], ``task``); ``metrics`` maps every named loss (``loss`` plus
  auxiliary ones such as ``video``, ``motion``, ``flow``) to a Python float.
* ``predict_action_chunk(obs) -> Tensor[B, H, action_dim]``: one chunk of ``H =
  chunk_size`` actions for the current observation (normalised space: normalisation
  lives outside the model).
* ``select_action(obs) -> Tensor[B, action_dim]``: closed-loop control, one action per
  call. By default an *action queue*: a chunk is predicted, its first
  ``n_action_steps`` actions are executed one per call, then the next chunk is
  predicted. With ``temporal_ensemble_m`` set, a chunk is predicted at *every* call and
  the overlapping predictions for the current step are averaged (:class:`TemporalEnsembler`).
* ``reset()``: forget the queue / ensemble at the start of an episode.

Models register themselves with :func:`register_policy` and are built by name with
:func:`make_policy`; :func:`policy_names` lists them.

Temporal ensembling (MIMO Alg. 2 line 4; ACT, Zhao et al. 2023)
----------------------------------------------------------------
At control step ``t`` the buffer holds every chunk prediction that covers ``t``: the
chunk predicted at step ``s`` covers ``s, ..., s + H - 1``, so the predictions for ``t``
come from ``s = max(0, t - H + 1), ..., t``. Index them ``i = 0, 1, ...`` in the order
they were stored, **oldest first** (``i = 0`` is the chunk predicted earliest). Then::

    a_t = sum_i w_i * B[i] / sum_i w_i,        w_i = exp(-m * i)

MIMO's Alg. 2 stores each new chunk into the buffer at its iteration (line 3) and
averages with ``w_i = exp(-m * i)`` (line 4), i.e. ``i`` counts the stored predictions in
storage order; the paper does not spell the ordering out further, so wamlab takes the
one of ACT (which MIMO builds on and compares against), whose reference code weights
``exp(-k * arange(n))`` over the predictions for the step ordered oldest first. Hence, for
``m > 0`` **the oldest prediction gets the largest weight** (``w_0 = 1``) and newer ones
decay; ``m = 0`` is a plain mean; ``m < 0`` would favour the newest prediction.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import types
import typing
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from wamlab import keys
from wamlab.errors import ConfigError, MissingKeyError, PolicyInputError

__all__ = [
    "Policy",
    "PolicyConfig",
    "TemporalEnsembler",
    "FLOW_HEAD_REMEDY",
    "augment_state",
    "make_config",
    "make_policy",
    "offline_temporal_ensemble",
    "policy_class",
    "policy_names",
    "register_policy",
    "resolve_device",
]


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` / ``None`` -> ``cuda`` when available else ``cpu``; otherwise ``torch.device(device)``."""
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


# ----------------------------------------------------------------------------------
# config


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_tuple_type(tp: Any) -> bool:
    """True for ``tuple[...]`` and ``tuple[...] | None`` annotations."""
    if typing.get_origin(tp) is tuple or tp is tuple:
        return True
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return any(_is_tuple_type(a) for a in typing.get_args(tp))
    return False


@dataclasses.dataclass
class PolicyConfig:
    """Fields every policy shares; models subclass it and add their own.

    Attributes:
        name: registry name of the policy (``"bc"``, ...); subclasses set the default.
        preset: the preset the values came from (``"cpu"`` small enough for the 2-core
            CPU, ``"paper"`` the paper's sizes); build with :meth:`from_preset`.
        chunk_size: ``H``, actions per predicted chunk.
        n_action_steps: actions of each chunk executed by :meth:`Policy.select_action`
            before the next chunk is predicted (``1 <= n_action_steps <= chunk_size``).
        action_dim: ``A``, size of one action.
        state_dim: size of ``observation.state`` (0: the policy uses no state).
        cameras: camera names; the policy reads ``observation.images.<camera>``.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``, ``"cuda:1"``...
        temporal_ensemble_m: ``None`` (action queue) or the attenuation ``m`` of
            temporal ensembling (MIMO Alg. 2, ACT); needs ``n_action_steps == 1``.
        state_dropout: training only: the probability that a sample's whole
            ``observation.state`` (every frame of its history) is replaced by zeros, the
            middle of the normalised range (see :func:`augment_state`).
        state_noise: training only: the standard deviation of Gaussian noise added to the
            normalised ``observation.state``.
        hidden_state: entries of ``observation.state`` the policy never sees, by the
            dataset's state names: an ingredient (``"base_lin_vel"``: all its entries) or one
            entry (``"base_lin_vel.0"``). The normalizer built for the training sets them to
            0, the middle of the normalised range, in every training batch and closed-loop
            observation (:class:`wamlab.data.Normalizer` ``hidden``; resolved against the
            data by :func:`wamlab.prepare.quantile_normalizer`).
        noise_scale: inference only, for the flow-matching heads: the scale of the prior
            sample the action ODE starts from (:attr:`wamlab.nn.flow.FlowMatching.noise_scale`;
            1 = sample, 0 = integrate from the prior's mean). Heads without a prior ignore it.
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    name: str = "policy"
    preset: str = "cpu"
    chunk_size: int = 16
    n_action_steps: int = 8
    action_dim: int = 7
    state_dim: int = 8
    cameras: tuple[str, ...] = ("head",)
    device: str = "auto"
    temporal_ensemble_m: float | None = None
    state_dropout: float = 0.0
    state_noise: float = 0.0
    hidden_state: tuple[str, ...] = ()
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        # JSON gives lists where the dataclass wants tuples
        for f, tp in _field_types(type(self)).items():
            if f in {x.name for x in dataclasses.fields(self)} and _is_tuple_type(tp):
                value = getattr(self, f)
                if isinstance(value, list):
                    setattr(self, f, tuple(value))
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"PolicyConfig.name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.preset, str) or not self.preset:
            raise ConfigError(f"{self._where('preset')} must be a non-empty string, got {self.preset!r}")
        if self.PRESETS and self.preset not in self.PRESETS:
            raise ConfigError(
                f"{self._where('preset')} must be one of {sorted(self.PRESETS)}, got {self.preset!r}"
            )
        self._check_int("chunk_size", minimum=1)
        self._check_int("n_action_steps", minimum=1)
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(
                f"{self._where('n_action_steps')} ({self.n_action_steps}) must be <= chunk_size "
                f"({self.chunk_size})"
            )
        self._check_int("action_dim", minimum=1)
        self._check_int("state_dim", minimum=0)
        if isinstance(self.cameras, str) or not isinstance(self.cameras, tuple):
            raise ConfigError(
                f"{self._where('cameras')} must be a tuple of camera names, got {self.cameras!r}"
            )
        for cam in self.cameras:
            try:
                keys.image_key(cam)
            except (ValueError, TypeError) as exc:
                raise ConfigError(f"{self._where('cameras')}: {exc}") from None
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"{self._where('cameras')} has duplicates: {self.cameras!r}")
        if self.state_dim == 0 and not self.cameras:
            raise ConfigError(
                f"{type(self).__name__}: a policy needs an input: state_dim is 0 and cameras is empty"
            )
        try:
            resolve_device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(f"{self._where('device')} is not a device: {self.device!r} ({exc})") from None
        self._check_float("state_dropout", minimum=0.0, maximum=1.0)
        self._check_float("state_noise", minimum=0.0)
        if isinstance(self.hidden_state, str) or not isinstance(self.hidden_state, tuple) or not all(
                isinstance(n, str) and n for n in self.hidden_state):
            raise ConfigError(f"{self._where('hidden_state')} must be a tuple of state names, got {self.hidden_state!r}")
        if self.hidden_state and self.state_dim == 0:
            raise ConfigError(f"{self._where('hidden_state')} is set but the policy has no state (state_dim=0)")
        self._check_float("noise_scale", minimum=0.0)
        if self.temporal_ensemble_m is not None:
            m = self.temporal_ensemble_m
            if isinstance(m, bool) or not isinstance(m, int | float) or not math.isfinite(m):
                raise ConfigError(
                    f"{self._where('temporal_ensemble_m')} must be a finite number or None, got {m!r}"
                )
            if self.n_action_steps != 1:
                raise ConfigError(
                    f"{self._where('temporal_ensemble_m')} is set, so n_action_steps must be 1 "
                    f"(a chunk is predicted every step), got n_action_steps={self.n_action_steps}"
                )

    # -- helpers for subclasses' validation
    def _where(self, field: str) -> str:
        return f"{type(self).__name__}.{field}"

    def _check_int(self, field: str, *, minimum: int | None = None) -> None:
        value = getattr(self, field)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self._where(field)} must be an int, got {value!r}")
        if minimum is not None and value < minimum:
            raise ConfigError(f"{self._where(field)} must be >= {minimum}, got {value}")

    def _check_float(self, field: str, *, minimum: float | None = None, maximum: float | None = None,
                     allow_none: bool = False) -> None:
        value = getattr(self, field)
        if value is None and allow_none:
            return
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"{self._where(field)} must be a finite number, got {value!r}")
        if minimum is not None and value < minimum:
            raise ConfigError(f"{self._where(field)} must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise ConfigError(f"{self._where(field)} must be <= {maximum}, got {value}")

    def _check_choice(self, field: str, choices: Sequence[Any]) -> None:
        value = getattr(self, field)
        if value not in choices:
            raise ConfigError(f"{self._where(field)} must be one of {list(choices)}, got {value!r}")

    # -- serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every field (tuples become lists)."""

        def plain(v: Any) -> Any:
            if isinstance(v, tuple | list):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; an unknown key raises ValueError naming it."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{cls.__name__}.from_dict needs a mapping, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"{cls.__name__} has no field(s) {unknown} (fields: {sorted(names)})")
        return cls(**dict(data))

    @classmethod
    def from_preset(cls, preset: str = "cpu", **overrides: Any) -> PolicyConfig:
        """The preset's values, then ``overrides`` (field names; unknown ones raise)."""
        if cls.PRESETS and preset not in cls.PRESETS:
            raise ConfigError(f"{cls.__name__}: unknown preset {preset!r} (have: {sorted(cls.PRESETS)})")
        values = dict(cls.PRESETS.get(preset, {}))
        values.update(overrides)
        values["preset"] = preset
        return cls.from_dict(values)

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


# ----------------------------------------------------------------------------------
# temporal ensembling


def _ensemble_weights(m: float, n: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """``w_i = exp(-m * i)`` for ``i < n`` and their running sums ``W_c = w_0 + ... + w_c``.

    The running sums are accumulated left to right in ``dtype``, exactly as the offline
    reference accumulates its denominator, so both give bit-identical results.
    """
    w = torch.tensor([math.exp(-m * i) for i in range(n)], dtype=dtype, device=device)
    cum = torch.empty_like(w)
    acc = w[0].clone()
    cum[0] = acc
    for i in range(1, n):
        acc = acc + w[i]
        cum[i] = acc
    return w, cum


class TemporalEnsembler:
    """Online temporal ensembling of overlapping action chunks (MIMO Alg. 2, ACT).

    Call :meth:`update` once per control step with the chunk ``[B, H, A]`` predicted at
    that step; it returns the action ``[B, A]`` to execute, the weighted average of every
    stored prediction for the current step with ``w_i = exp(-m * i)``, ``i = 0`` the
    **oldest** prediction (largest weight for ``m > 0``; see the module docstring).

    Memory is ``O(B * H * A)``: for each of the next ``H - 1`` steps it keeps the weighted
    sum of the predictions so far and how many there were, and adds the new chunk's
    weighted prediction to each (the new prediction is the newest, so its index is the
    count so far). The result equals :func:`offline_temporal_ensemble` bit for bit.
    """

    def __init__(self, m: float, chunk_size: int) -> None:
        if isinstance(m, bool) or not isinstance(m, int | float) or not math.isfinite(m):
            raise ConfigError(f"TemporalEnsembler: m must be a finite number, got {m!r}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ConfigError(f"TemporalEnsembler: chunk_size must be an int >= 1, got {chunk_size!r}")
        self.m = float(m)
        self.chunk_size = chunk_size
        self._w: Tensor | None = None
        self._cum: Tensor | None = None
        self.reset()

    def reset(self) -> None:
        """Forget all stored predictions (start of an episode)."""
        self._num: Tensor | None = None  # [B, H-1, A] weighted sums for steps t+1 .. t+H-1
        self._count: Tensor | None = None  # [H-1] number of predictions in each sum

    @property
    def steps(self) -> int:
        """Number of updates since the last reset (0 right after reset)."""
        return self._steps if self._num is not None else 0

    def update(self, chunk: Tensor) -> Tensor:
        """Add the chunk ``[B, H, A]`` predicted now; return the action ``[B, A]`` for now."""
        if chunk.ndim != 3 or chunk.shape[1] != self.chunk_size:
            raise PolicyInputError(
                f"TemporalEnsembler.update: chunk must be [B, {self.chunk_size}, A], got {tuple(chunk.shape)}"
            )
        if self._w is None or self._w.dtype != chunk.dtype or self._w.device != chunk.device:
            self._w, self._cum = _ensemble_weights(self.m, self.chunk_size, chunk.dtype, chunk.device)
        w, cum = self._w, self._cum
        if self._num is None:
            num = chunk * w[0]
            count = torch.ones(self.chunk_size, dtype=torch.long, device=chunk.device)
            self._steps = 0
        else:
            if self._num.shape[0] != chunk.shape[0] or self._num.shape[2] != chunk.shape[2]:
                raise PolicyInputError(
                    f"TemporalEnsembler.update: chunk batch/action shape {tuple(chunk.shape)} differs "
                    f"from the previous chunks' [{self._num.shape[0]}, H, {self._num.shape[2]}]; call reset()"
                )
            # the new chunk is the newest prediction for each overlapped step: index = count so far
            old = self._num + w[self._count].view(1, -1, 1) * chunk[:, :-1]
            num = torch.cat([old, chunk[:, -1:] * w[0]], dim=1)
            count = torch.cat([self._count + 1, self._count.new_ones(1)])
        action = num[:, 0] / cum[count[0] - 1]
        self._num, self._count = num[:, 1:], count[1:]
        self._steps += 1
        return action


def offline_temporal_ensemble(chunks: Sequence[Tensor] | Tensor, m: float) -> Tensor:
    """Slow reference of temporal ensembling, straight from the formula.

    Args:
        chunks: ``T`` chunks ``[B, H, A]`` (a sequence, or a tensor ``[T, B, H, A]``), the
            chunk at position ``s`` predicted at control step ``s``.
        m: attenuation; ``w_i = exp(-m * i)``, ``i = 0`` the oldest prediction.

    Returns:
        ``[T, B, A]``: for each step ``t``, ``sum_i w_i * chunks[s_i][:, t - s_i] / sum_i w_i``
        over ``s_i = max(0, t - H + 1) + i, ..., t`` (oldest first), accumulated left to right.
    """
    chunks = list(chunks)
    if not chunks:
        raise PolicyInputError("offline_temporal_ensemble: no chunks")
    horizon = chunks[0].shape[1]
    dtype, device = chunks[0].dtype, chunks[0].device
    out = []
    for t in range(len(chunks)):
        first = max(0, t - horizon + 1)
        num = torch.zeros_like(chunks[0][:, 0])
        den = torch.zeros((), dtype=dtype, device=device)
        for i, s in enumerate(range(first, t + 1)):
            w_i = torch.tensor(math.exp(-m * i), dtype=dtype, device=device)
            num = num + w_i * chunks[s][:, t - s]
            den = den + w_i
        out.append(num / den)
    return torch.stack(out)


# ----------------------------------------------------------------------------------
# proprioception augmentation (training only)


def augment_state(batch: Mapping[str, Any], *, dropout: float, noise: float,
                  generator: torch.Generator | None = None) -> Mapping[str, Any]:
    """``batch`` with its normalised ``observation.state`` dropped out and / or noised.

    Why: the robot's state holds the previous action almost verbatim (joint positions
    track the previous joint targets; the base velocity is the integrated locomotion
    command; ``hand_command`` is the last hand action). A head that sees it can fit the
    demos by copying it and ignore the cameras, then never starts the motions the images
    call for (the copycat / causal-confusion failure of imitation learning; Wen et al.
    2020, de Haan et al. 2019). Dropping the state for a random subset of the training
    samples, or blurring it with noise, forces the images to carry the decision.

    Each sample's state (all frames of a ``[B, T, S]`` history alike) is replaced by zeros
    with probability ``dropout``; then ``N(0, noise**2)`` is added to every entry. Draws
    come from ``generator`` (default: the global torch RNG, which the training loop seeds
    and checkpoints, so a resumed run draws the same masks). A batch without a float
    state with a batch dimension is returned unchanged (the policy's input check then
    names what is wrong with it); otherwise a shallow copy with the new state.
    """
    state = batch.get(keys.OBS_STATE) if isinstance(batch, Mapping) else None
    if ((dropout <= 0 and noise <= 0) or not isinstance(state, Tensor) or not state.is_floating_point()
            or state.ndim == 0):
        return batch
    out = dict(batch)
    if dropout > 0:
        keep = torch.rand(state.shape[0], generator=generator, device="cpu") >= dropout
        keep = keep.to(device=state.device, dtype=state.dtype).view(-1, *([1] * (state.ndim - 1)))
        state = state * keep
    if noise > 0:
        eps = torch.randn(state.shape, generator=generator, device="cpu", dtype=state.dtype)
        state = state + noise * eps.to(state.device)
    out[keys.OBS_STATE] = state
    return out


#: The settings every flow-matching head's "cpu" preset applies against the
#: proprioception trap (see :func:`augment_state`): drop the state for half of the
#: training samples, and integrate the action ODE from the prior's mean at inference.
#: Measured on the task ladder (``figures/bench/state_remedy.json``, made by
#: ``scripts/state_remedy_ablation.py``): each alone leaves the flow DiT far below ACT,
#: together they close most of the gap. The "paper" presets keep the papers' inputs and
#: sampler; where a paper fixes them, this is a labelled deviation in the model's docstring.
FLOW_HEAD_REMEDY: dict[str, float] = {"state_dropout": 0.5, "noise_scale": 0.0}


def _state_augmentation_hook(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
    """Forward pre-hook of every :class:`Policy`: :func:`augment_state` on the training
    batch (``forward`` only, in training mode; inference never sees it)."""
    config = getattr(module, "config", None)
    if not module.training or not args or config is None:
        return None
    if not (config.state_dropout > 0 or config.state_noise > 0):
        return None
    return (augment_state(args[0], dropout=config.state_dropout, noise=config.state_noise), *args[1:])


# ----------------------------------------------------------------------------------
# policy base


class _BatchTypeError(PolicyInputError, TypeError):
    """The batch is not a mapping (a ``TypeError`` too, as before the error hierarchy)."""


def _real_tensor(value: Any) -> bool:
    return (isinstance(value, Tensor) and not value.is_complex() and value.dtype != torch.bool)


def _describe(value: Any) -> str:
    if isinstance(value, Tensor):
        return f"{value.dtype} tensor of shape {tuple(value.shape)}"
    shape = getattr(value, "shape", None)
    return f"{type(value).__name__}" + (f" of shape {tuple(shape)}" if shape is not None else "")


class Policy(nn.Module):
    """Base class of every policy (see the module docstring for the API).

    Subclasses set ``config_class``, implement :meth:`forward` and
    :meth:`predict_action_chunk`, and may extend :meth:`input_keys`.
    """

    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    name: ClassVar[str] = "policy"

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}"
            )
        self.config = config
        self._queue: deque[Tensor] = deque()
        self._ensembler = (
            TemporalEnsembler(config.temporal_ensemble_m, config.chunk_size)
            if config.temporal_ensemble_m is not None
            else None
        )
        self.register_forward_pre_hook(_state_augmentation_hook)

    # -- batch contract
    def input_keys(self) -> list[str]:
        """Observation keys :meth:`predict_action_chunk` reads."""
        out = [keys.image_key(c) for c in self.config.cameras]
        if self.config.state_dim > 0:
            out.insert(0, keys.OBS_STATE)
        return out

    def target_keys(self) -> list[str]:
        """Keys :meth:`forward` needs besides :meth:`input_keys`."""
        return [keys.ACTION]

    def frozen_encoders(self) -> tuple[tuple[str, str], ...]:
        """``(name, preset)`` of every frozen visual encoder (``wamlab.encoders.registry``) whose
        features this policy reads, in training or closed loop. Its training checkpoints record
        the encoder each names, and loading one runs the policy on that encoder whatever the
        current code would build (``registry.pin_encoders``). Default: none."""
        return ()

    def observation_history(self) -> tuple[int, int]:
        """``(frames, stride)``: the observation history the policy reads.

        At frame ``t`` every observation key of :meth:`input_keys` holds the ``frames``
        frames ``t - stride * (frames - 1), ..., t - stride, t``, oldest first, as
        ``[B, frames, ...]``; positions before the episode start repeat its first frame and
        are True in ``<key>_is_pad`` (the LeRobot convention). This is the one declaration
        that both the training windows (:func:`wamlab.prepare.default_prepare` and the
        models' prepare hooks) and closed-loop evaluation
        (:meth:`wamlab.processor.ObservationAdapter.for_policy`) build from.

        Default: the config's ``context`` and ``decimation`` fields where it has them
        (Being-M0.7's prior context), else ``(1, 1)``, the current frame only. A model
        whose config names its history otherwise overrides this.
        """
        c = self.config
        return int(getattr(c, "context", 1)), int(getattr(c, "decimation", 1))

    def check_batch(self, batch: Mapping[str, Any], *, training: bool = True) -> None:
        """Validate a batch (``training=True``) or an observation before the model sees it.

        Raises :class:`~wamlab.errors.MissingKeyError` (a ``KeyError``) naming the first
        missing key and listing the batch's keys, and :class:`~wamlab.errors.PolicyInputError`
        (a ``ValueError``) naming the key whose value is wrong:

        * ``observation.state``: a real-valued tensor ``[B, state_dim]`` or ``[B, T, state_dim]``,
          finite;
        * ``observation.images.<camera>``: a uint8 or float tensor ``[B, 3, H, W]`` or
          ``[B, T, 3, H, W]``;
        * ``action`` (training): a float tensor ``[B, H, action_dim]``, finite;
          ``action_is_pad`` (if given): bool ``[B, H]``;
        * ``task``: a string or a list of ``B`` strings;
        * every tensor the same batch size ``B >= 1``.

        Keys a model adds to :meth:`input_keys` / :meth:`target_keys` beyond these are
        checked for presence only (models validate their own extras).
        """
        if not isinstance(batch, Mapping):
            raise _BatchTypeError(
                f"{self.name}: a batch must be a dict of tensors, got {type(batch).__name__}")
        needed = self.input_keys() + (self.target_keys() if training else [])
        for key in needed:
            if key not in batch:
                raise MissingKeyError(
                    f"{self.name}: batch has no key {key!r} (it has: {sorted(map(str, batch))})"
                )
        sizes: dict[str, int] = {}
        for key in dict.fromkeys(needed):
            self._check_value(key, batch[key], sizes)
        pad_key = keys.pad_key(keys.ACTION)
        if training and keys.ACTION in needed and batch.get(pad_key) is not None:
            pad, act = batch[pad_key], batch[keys.ACTION]
            if not isinstance(pad, Tensor) or pad.dtype != torch.bool or tuple(pad.shape) != tuple(act.shape[:2]):
                raise PolicyInputError(
                    f"{self.name}: {pad_key!r} must be a bool tensor of shape {tuple(act.shape[:2])} "
                    f"(the action's [B, H]), got {_describe(pad)}")
        if len(set(sizes.values())) > 1:
            raise PolicyInputError(f"{self.name}: the batch sizes of the keys differ: {sizes}")

    def _check_value(self, key: str, value: Any, sizes: dict[str, int]) -> None:
        """Check one known key (see :meth:`check_batch`); record its batch size in ``sizes``."""
        name, c = self.name, self.config
        if key == keys.TASK:
            if isinstance(value, str):
                return
            if not isinstance(value, list | tuple) or not all(isinstance(t, str) for t in value):
                raise PolicyInputError(f"{name}: {key!r} must be a string or a list of strings, "
                                       f"got {_describe(value)}")
            sizes[key] = len(value)
            return
        if key == keys.OBS_STATE:
            expect = f"a real-valued tensor [B, {c.state_dim}] or [B, T, {c.state_dim}]"
            ok = _real_tensor(value) and value.ndim in (2, 3) and value.shape[-1] == c.state_dim
        elif key.startswith(keys.OBS_IMAGES + "."):
            expect = "a uint8 or float tensor [B, 3, H, W] or [B, T, 3, H, W]"
            ok = (_real_tensor(value) and value.ndim in (4, 5) and value.shape[-3] == 3
                  and value.shape[-1] > 0 and value.shape[-2] > 0)
        elif key == keys.ACTION:
            expect = f"a float tensor [B, H, {c.action_dim}]"
            ok = (isinstance(value, Tensor) and value.is_floating_point() and value.ndim == 3
                  and value.shape[1] > 0 and value.shape[-1] == c.action_dim)
        else:
            if isinstance(value, Tensor) and value.ndim > 0:
                sizes[key] = int(value.shape[0])
            return
        if not ok:
            raise PolicyInputError(f"{name}: {key!r} must be {expect}, got {_describe(value)}")
        if value.shape[0] < 1:
            raise PolicyInputError(f"{name}: {key!r} has batch size 0")
        sizes[key] = int(value.shape[0])
        if key in (keys.OBS_STATE, keys.ACTION) and value.is_floating_point():
            if not bool(torch.isfinite(value).all()):
                raise PolicyInputError(f"{name}: {key!r} holds NaN or infinite values")

    # -- API
    def forward(self, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:  # pragma: no cover
        raise NotImplementedError

    def predict_action_chunk(self, obs: Mapping[str, Any]) -> Tensor:  # pragma: no cover
        raise NotImplementedError

    @torch.no_grad()
    def select_action(self, obs: Mapping[str, Any]) -> Tensor:
        """One action ``[B, action_dim]`` per call (action queue or temporal ensembling)."""
        if self._ensembler is not None:
            return self._ensembler.update(self._checked_chunk(obs))
        if not self._queue:
            chunk = self._checked_chunk(obs)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))  # n_action_steps tensors [B, A]
        return self._queue.popleft()

    def reset(self) -> None:
        """Forget queued actions / ensembled predictions (call at every episode start)."""
        self._queue.clear()
        if self._ensembler is not None:
            self._ensembler.reset()

    def _checked_chunk(self, obs: Mapping[str, Any]) -> Tensor:
        chunk = self.predict_action_chunk(obs)
        h, a = self.config.chunk_size, self.config.action_dim
        if chunk.ndim != 3 or tuple(chunk.shape[1:]) != (h, a):
            raise RuntimeError(
                f"{self.name}.predict_action_chunk returned shape {tuple(chunk.shape)}, expected [B, {h}, {a}]"
            )
        return chunk

    @property
    def device(self) -> torch.device:
        """Where the policy lives: its first parameter's device, else its first buffer's,
        else the CPU (a policy without either)."""
        for tensor in self.parameters():
            return tensor.device
        for tensor in self.buffers():
            return tensor.device
        return torch.device("cpu")

    def num_parameters(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)


# ----------------------------------------------------------------------------------
# registry

_REGISTRY: dict[str, type[Policy]] = {}

# Modules that register a policy when imported (imported lazily by make_policy /
# policy_names, so `import wamlab.policy` stays light). A model package not listed here
# is still found by make_policy(name) if it lives at wamlab.models.<name>.
_POLICY_MODULES: dict[str, str] = {
    "bc": "wamlab.models.baselines.bc",
    "act": "wamlab.models.baselines.act",
    "diffusion": "wamlab.models.baselines.diffusion",
    "flow_dit": "wamlab.models.baselines.flow_dit",
    "bet": "wamlab.models.baselines.bet",
    "being": "wamlab.models.being.model",
    "flomo": "wamlab.models.flomo.model",
    "mimo": "wamlab.models.mimo.model",
    "last": "wamlab.models.last.model",
    "rise": "wamlab.models.rise.model",
}


def register_policy(name: str) -> Callable[[type[Policy]], type[Policy]]:
    """Class decorator: register a :class:`Policy` subclass under ``name``."""
    if not isinstance(name, str) or not name or "/" in name:
        raise ConfigError(f"policy name must be a non-empty string without '/', got {name!r}")

    def deco(cls: type[Policy]) -> type[Policy]:
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise TypeError(f"register_policy({name!r}) decorates Policy subclasses, got {cls!r}")
        old = _REGISTRY.get(name)
        if old is not None and (old.__module__, old.__qualname__) != (cls.__module__, cls.__qualname__):
            raise ConfigError(
                f"policy name {name!r} is already registered by {old.__module__}.{old.__qualname__}"
            )
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _import_for(name: str) -> None:
    if name in _REGISTRY:
        return
    candidates = [_POLICY_MODULES[name]] if name in _POLICY_MODULES else []
    candidates += [f"wamlab.models.{name}", f"wamlab.models.{name}.model"]
    for module in candidates:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and (module == exc.name or module.startswith(exc.name + ".")):
                continue  # that module does not exist: try the next
            raise
        if name in _REGISTRY:
            return


def policy_class(name: str) -> type[Policy]:
    """The class registered as ``name`` (its module is imported on first use)."""
    _import_for(name)
    if name not in _REGISTRY:
        raise ConfigError(f"unknown policy {name!r} (have: {', '.join(policy_names()) or 'none'})")
    return _REGISTRY[name]


def policy_names() -> list[str]:
    """Sorted names of every available policy (imports the known model modules)."""
    for name in _POLICY_MODULES:
        try:
            _import_for(name)
        except ModuleNotFoundError:  # a dependency of that model is missing
            continue
    return sorted(_REGISTRY)


def make_config(name: str, preset: str = "cpu", **overrides: Any) -> PolicyConfig:
    """The config of policy ``name`` from ``preset`` with ``overrides``."""
    return policy_class(name).config_class.from_preset(preset, **overrides)


def make_policy(
    name: str, config: PolicyConfig | Mapping[str, Any] | None = None, **overrides: Any
) -> Policy:
    """Build policy ``name`` on its config's device.

    Args:
        name: registry name.
        config: a config instance of that policy, a dict (``to_dict()`` output), or
            ``None`` for the ``"cpu"`` preset.
        overrides: field changes applied on top (validated).
    """
    cls = policy_class(name)
    cc = cls.config_class
    if config is None:
        config = cc.from_preset(overrides.pop("preset", "cpu"), **overrides)
    elif isinstance(config, Mapping):
        config = cc.from_dict({**config, **overrides})
    elif isinstance(config, cc):
        config = dataclasses.replace(config, **overrides) if overrides else config
    else:
        raise TypeError(f"make_policy({name!r}): config must be a {cc.__name__} or dict, got {type(config).__name__}")
    if config.name != name:
        raise ConfigError(f"make_policy({name!r}): config.name is {config.name!r}")
    policy = cls(config)
    return policy.to(resolve_device(config.device))
