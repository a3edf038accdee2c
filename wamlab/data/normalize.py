"""Normalization outside the model (DESIGN.md), saved with checkpoints as JSON.

Every mode is an affine map ``y = (x - center) / scale``, inverted exactly (up to float
rounding) by ``x = y * scale + center``:

============ ====================================== =====================================
mode         center                                 scale
============ ====================================== =====================================
quantile     ``(lo + hi) / 2``, lo/hi = ``quantiles`` ``(hi - lo) / 2``: [lo, hi] -> [-1, 1]
             (default ``q01``, ``q99``; LaST/FLOMO)
minmax       ``(min + max) / 2``                    ``(max - min) / 2``: [min, max] -> [-1, 1]
zscore       ``mean``                               ``std`` (latent targets)
identity     0                                      1
============ ====================================== =====================================

**Constant features.** Where the half-range (or std) is below ``eps`` the feature counts as
constant: :meth:`~Normalizer.normalize` maps it to ``x - center`` (scale 1: 0 on the data,
no division by a vanishing range) and :meth:`~Normalizer.unnormalize` returns its constant
``center`` whatever the value. Two failures this rules out, both measured closed loop:

* an input that barely varies in the demonstrations (Being's left-hand closure on
  PushToMark: 99th percentile 1.6e-5, half-range 8e-6 at ``eps = 1e-8``) is amplified by
  the inverse of its tiny range once the policy's own state leaves it (a closure of 0.03
  read as 4,000, then 60,000), and the policy's output stops depending on its observation;
  ``eps = 1e-4`` (diffusion_policy's ``range_eps``) treats such a feature as constant;
* an output the demonstrations never move (that left hand, whose command is 0 in every
  demonstration) would otherwise pass the policy's error through unscaled: a flow head's
  sampling error there commands a hand the expert never uses. Held at its constant, the
  policy cannot command anything but the demonstrations' value on it.

The inverse is exact on the data (a constant feature equals its centre there) and
elsewhere on every non-constant feature; ``hold_constant=False`` gives the plain affine
inverse, exact everywhere (the map before this rule, kept to measure what it changes).
Values outside ``[lo, hi]`` map outside [-1, 1]; ``clip=True`` clamps the normalized
quantile / minmax values to [-1, 1] (then the inverse is exact only inside the range).

Keys: ``modes`` names batch keys. A key's stats are ``stats[key]``, else (for
``future.<name>``) those of ``observation.<name>``, else ``stats[sources[key]]``. Keys
absent from a batch are skipped; other batch entries pass through unchanged.

Hidden entries: ``hidden={key: [i, ...]}`` sets entries ``i`` of the last axis of ``key`` to
0 after normalizing, the middle of the normalised range, so that a policy trained and run
through this normalizer never sees them (e.g. the base velocity in ``observation.state``,
which is the integrated locomotion command: see ``wamlab.policy.augment_state``). Training
batches and closed-loop observations both pass the checkpoint's normalizer, so the two can
never disagree on what is hidden. :meth:`unnormalize` cannot bring hidden entries back: it
returns their centre.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.data.errors import MissingStatsError, StatsError
from wamlab.errors import ConfigError

__all__ = ["MODES", "Normalizer"]

MODES = ("quantile", "zscore", "minmax", "identity")


class Normalizer:
    """Normalize / unnormalize batches of tensors with dataset stats.

    Args:
        stats: ``{key: {stat: array-like}}`` (e.g. :attr:`WamDataset.stats`).
        modes: batch key -> one of :data:`MODES`.
        quantiles: the two quantile stats used by ``"quantile"``.
        clip: clamp normalized quantile/minmax values to [-1, 1].
        eps: a half-range / std below this makes the feature constant (see the module
            docstring; the default is diffusion_policy's ``range_eps``).
        hold_constant: :meth:`unnormalize` returns a constant feature's constant (see the
            module docstring); False: ``y * 1 + center`` there.
        sources: batch key -> stats key, for keys whose stats have another name.
        hidden: batch key -> indices of its last axis set to 0 after normalizing (see the
            module docstring); each key must be normalized (a mode other than identity).
    """

    def __init__(
        self,
        stats: Mapping[str, Mapping[str, Any]],
        modes: Mapping[str, str],
        quantiles: Sequence[str] = ("q01", "q99"),
        *,
        clip: bool = False,
        eps: float = 1e-4,
        hold_constant: bool = True,
        sources: Mapping[str, str] | None = None,
        hidden: Mapping[str, Sequence[int]] | None = None,
    ):
        if len(quantiles) != 2:
            raise ConfigError(f"quantiles must name two stats (low, high), got {quantiles!r}")
        self.modes = dict(modes)
        self.quantiles = (str(quantiles[0]), str(quantiles[1]))
        self.clip = bool(clip)
        self.eps = float(eps)
        self.hold_constant = bool(hold_constant)
        self.sources = dict(sources or {})
        self.stats: dict[str, dict[str, np.ndarray]] = {}
        self._center: dict[str, np.ndarray] = {}
        self._scale: dict[str, np.ndarray] = {}
        self._inverse_scale: dict[str, np.ndarray] = {}  # 0 on constant features: unnormalize holds them
        self._cache: dict[tuple[str, torch.device, torch.dtype], tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        for key, mode in self.modes.items():
            if mode not in MODES:
                raise ConfigError(f"mode of {key!r} must be one of {MODES}, got {mode!r}")
            if mode == "identity":
                continue
            need = {"quantile": self.quantiles, "minmax": ("min", "max"), "zscore": ("mean", "std")}[mode]
            skey = self._stats_key(key, stats)
            if skey is None:
                raise MissingStatsError(f"no stats for {key!r} (mode {mode!r}); have: {', '.join(stats)}")
            entry = {}
            for s in need:
                if s not in stats[skey]:
                    raise MissingStatsError(f"stats of {skey!r} lack {s!r} (needed by mode {mode!r} of {key!r})")
                entry[s] = np.asarray(stats[skey][s], dtype=np.float64)
            if not np.isfinite(entry[need[0]]).all() or not np.isfinite(entry[need[1]]).all():
                raise StatsError(f"stats {need} of {skey!r} are not finite")
            self.stats[key] = entry
            a, b = entry[need[0]], entry[need[1]]
            if mode == "zscore":
                center, scale = a, b
            else:
                center, scale = (a + b) / 2.0, (b - a) / 2.0
            self._center[key] = center
            constant = np.abs(scale) < self.eps
            self._scale[key] = np.where(constant, 1.0, scale)
            self._inverse_scale[key] = np.where(constant, 0.0 if self.hold_constant else 1.0, scale)
        self.hidden: dict[str, tuple[int, ...]] = {}
        self._hidden_cache: dict[tuple[str, torch.device], torch.Tensor] = {}
        for key, dims in (hidden or {}).items():
            if key not in self._center:
                raise ConfigError(f"hidden: {key!r} is not a normalized key (normalized: {sorted(self._center)})")
            width = int(np.asarray(self._center[key]).reshape(-1).shape[0])
            dims = list(dims)
            if not dims or not all(isinstance(i, int | np.integer) and not isinstance(i, bool) and 0 <= i < width
                                   for i in dims):
                raise ConfigError(f"hidden[{key!r}] must be indices in 0..{width - 1}, got {dims!r}")
            self.hidden[key] = tuple(sorted({int(i) for i in dims}))

    def _stats_key(self, key: str, stats: Mapping[str, Any]) -> str | None:
        if key in self.sources:
            return self.sources[key] if self.sources[key] in stats else None
        if key in stats:
            return key
        if key.startswith(keys.FUTURE_PREFIX):
            alt = keys.OBS_PREFIX + key[len(keys.FUTURE_PREFIX):]
            if alt in stats:
                return alt
        return None

    def _params(self, key: str, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(center, scale, inverse scale)`` of ``key`` as tensors of ``x``'s device and dtype."""
        dtype = x.dtype if x.is_floating_point() else torch.float32
        ck = (key, x.device, dtype)
        if ck not in self._cache:
            self._cache[ck] = tuple(torch.as_tensor(v[key], dtype=dtype, device=x.device)
                                    for v in (self._center, self._scale, self._inverse_scale))
        return self._cache[ck]

    def _apply(self, batch: Mapping[str, Any], inverse: bool) -> dict[str, Any]:
        out = dict(batch)
        for key, mode in self.modes.items():
            if mode == "identity" or key not in batch:
                continue
            x = batch[key]
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"batch[{key!r}] must be a tensor, got {type(x).__name__}")
            center, scale, inverse_scale = self._params(key, x)
            x = x if x.is_floating_point() else x.to(center.dtype)
            if inverse:
                out[key] = x * inverse_scale + center
            else:
                y = (x - center) / scale
                if self.clip and mode in ("quantile", "minmax"):
                    y = y.clamp(-1.0, 1.0)
                if key in self.hidden:
                    y = y.index_fill(-1, self._hidden_index(key, y.device), 0.0)
                out[key] = y
        return out

    def _hidden_index(self, key: str, device: torch.device) -> torch.Tensor:
        if (key, device) not in self._hidden_cache:
            self._hidden_cache[key, device] = torch.tensor(self.hidden[key], device=device)
        return self._hidden_cache[key, device]

    def normalize(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """A new dict with the known keys normalized (others unchanged)."""
        return self._apply(batch, inverse=False)

    def unnormalize(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The inverse of :meth:`normalize`."""
        return self._apply(batch, inverse=True)

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state (modes, options and the stats used) for checkpoints."""
        return {
            "modes": dict(self.modes),
            "quantiles": list(self.quantiles),
            "clip": self.clip,
            "eps": self.eps,
            "hold_constant": self.hold_constant,
            "stats": {k: {s: v.tolist() for s, v in d.items()} for k, d in self.stats.items()},
            **({"hidden": {k: list(v) for k, v in self.hidden.items()}} if self.hidden else {}),
        }

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> Normalizer:
        """Rebuild a normalizer saved with :meth:`state_dict`."""
        return cls(state["stats"], state["modes"], tuple(state["quantiles"]),
                   clip=bool(state["clip"]), eps=float(state["eps"]), hidden=state.get("hidden"),
                   hold_constant=bool(state.get("hold_constant", True)))
