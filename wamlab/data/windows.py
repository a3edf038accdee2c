"""Training windows over a dataset, mixtures of datasets, and their collate.

:class:`WindowDataset` has one sample per frame ``t`` of the selected episodes (LeRobot
convention). With ``K = context``, ``H = horizon``, ``d = decimation`` and episode length
``T`` a sample holds (LeRobot spellings, torch tensors):

* every observation key ``k`` over the context frames ``t - d*(K-1), ..., t - d, t``:
  ``k`` ``[K, ...]`` and ``k_is_pad`` ``[K]`` (True before the episode start; those
  positions repeat frame 0). RGB images come as float32 ``[K, 3, H, W]`` in [0, 1]
  (``image_dtype="uint8"``: uint8), depth as float32 metres ``[K, 1, H, W]``;
* ``action`` ``[H, A]``: frames ``t, t+1, ..., t+H-1`` at the dataset (action) rate, and
  ``action_is_pad`` ``[H]`` True past the episode end, where the action repeats the
  episode's last action (ACT / LeRobot);
* ``future``: ``{key: offsets}`` gives ``future.<name>`` ``[F, ...]`` at frames
  ``t + d*o`` for each offset ``o`` and ``future.<name>_is_pad``, where ``<name>`` is the
  key without its ``observation.`` prefix (``observation.images.wrist_left`` ->
  ``future.images.wrist_left``; ``observation.motion`` -> ``future.motion``). LaST's
  wrist targets are ``{"observation.images.wrist_left": (2, 4, 6, 8)}`` with ``d = 1``;
  offsets are in units of ``d`` frames, so with Being-M0.7's 5 Hz prior over 50 Hz
  actions (``d = 10``) offsets ``1..20`` are the prior's future frames and ``K = 5``
  its context;
* ``flow_window = T_f`` (FLOMO, T_f = 16): the tracks of the window that starts at
  ``t``, frames ``t, t+d, ..., t+d*(T_f-1)``: ``future.tracks`` ``[T_f, N, 3]``,
  ``future.tracks_visible`` ``[T_f, N]`` (if the dataset has visibility),
  ``future.scene_flow = tracks - tracks[0]`` (cumulative flow, FLOMO Eq. 2) and
  ``future.tracks_is_pad``; with ``flow_camera_key`` (a camera-to-world ``[4, 4]`` pose
  feature) the tracks are first expressed in that camera's frame at ``t``;
* ``task`` (str, at ``t``), ``embodiment`` (str: the feature at ``t``, else
  ``default_embodiment``), ``episode_index``, ``frame_index``, ``index``;
* modality masks (bool scalars): ``mask.video`` (the source has an
  ``observation.images.*`` image feature), ``mask.motion`` (it has
  ``observation.motion``), ``mask.action`` (it has the action key and, if it has
  ``action_available``, that is True at ``t``).

:class:`MixedDataset` concatenates sources (each sample gets ``source``: its name);
:func:`mixed_sampler` draws them so the *source* proportions are the given weights
whatever the sources' sizes (FLOMO App. B.3, Being-M0.7 §3.2); :func:`collate` batches
samples whose keys differ (missing tensors zero-filled, their ``_is_pad`` True, their
modality mask False).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, WeightedRandomSampler

from wamlab import keys
from wamlab import keys as K_
from wamlab.data.errors import FeatureError, OutOfRangeError
from wamlab.data.reader import WamDataset
from wamlab.errors import ConfigError

__all__ = ["MixedDataset", "WindowDataset", "collate", "future_name", "mixed_sampler"]

_MODALITY_MASKS = (keys.MASK_VIDEO, keys.MASK_MOTION, keys.MASK_ACTION)


def future_name(key: str) -> str:
    """``future.<name>`` of a dataset key (its ``observation.`` prefix dropped)."""
    name = key[len(keys.OBS_PREFIX):] if key.startswith(keys.OBS_PREFIX) else key
    return keys.future_key(name)


def _pos_int(value: Any, what: str, minimum: int = 1) -> int:
    try:
        ok = not isinstance(value, bool) and int(value) == value and value >= minimum
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ConfigError(f"{what} must be an int >= {minimum}, got {value!r}")
    return int(value)


class WindowDataset(Dataset):
    """Windows of context, action chunk and future targets (see the module docstring).

    Args:
        dataset: a :class:`~wamlab.data.reader.WamDataset`.
        context: K context frames (stride ``decimation``).
        horizon: H actions (0: no action key).
        keys: observation keys (default: every non-string ``observation.*`` feature).
        action_key: the action feature.
        future: dataset key -> frame offsets (units of ``decimation`` frames).
        decimation: stride of context / future / flow frames.
        flow_window: T_f for scene-flow windows (needs ``tracks_key``).
        episodes: episode indices to use (default all).
        tracks_key, visibility_key, flow_camera_key: features for ``flow_window``.
        image_dtype: ``"float32"`` ([0, 1]) or ``"uint8"`` for RGB images.
        default_embodiment: ``embodiment`` when the dataset has no such feature.
        allow_missing: requested keys the dataset lacks are left out (their modality
            mask is False) instead of raising; for mixtures of heterogeneous sources.
    """

    def __init__(
        self,
        dataset: WamDataset,
        *,
        context: int = 1,
        horizon: int = 16,
        keys: Sequence[str] | None = None,
        action_key: str = keys.ACTION,
        future: Mapping[str, Sequence[int]] | None = None,
        decimation: int = 1,
        flow_window: int | None = None,
        episodes: Sequence[int] | None = None,
        tracks_key: str = keys.OBS_TRACKS,
        visibility_key: str = keys.OBS_TRACKS_VISIBLE,
        flow_camera_key: str | None = None,
        image_dtype: str = "float32",
        default_embodiment: str = "robot",
        allow_missing: bool = False,
    ):
        self.dataset = dataset
        self.context = _pos_int(context, "context")
        self.horizon = _pos_int(horizon, "horizon", 0)
        self.decimation = _pos_int(decimation, "decimation")
        self.flow_window = None if flow_window is None else _pos_int(flow_window, "flow_window")
        if image_dtype not in ("float32", "uint8"):
            raise ConfigError(f"image_dtype must be 'float32' or 'uint8', got {image_dtype!r}")
        self.image_dtype = image_dtype
        self.default_embodiment = default_embodiment
        feats = dataset.features

        def present(k: str, what: str) -> bool:
            if k in feats:
                if feats[k].is_video:
                    raise FeatureError("mp4 video features cannot be decoded here", feature=k)
                return True
            if allow_missing:
                return False
            raise FeatureError(f"{what} is not a feature of the dataset (have: {', '.join(feats)})",
                               file=dataset.root, feature=k)

        if keys is None:
            keys = [k for k, s in feats.items()
                    if k.startswith(K_.OBS_PREFIX) and not s.is_string and not s.is_video]
        self.obs_keys = [k for k in keys if present(k, "observation key")]
        self.action_key = action_key if self.horizon and present(action_key, "action key") else None
        self.future: dict[str, np.ndarray] = {}
        for k, offsets in (future or {}).items():
            offs = np.asarray(list(offsets), dtype=np.int64)
            if offs.ndim != 1 or offs.size == 0 or (offs != np.asarray(list(offsets))).any():
                raise ConfigError(f"future offsets of {k!r} must be a non-empty list of ints")
            if present(k, "future key"):
                self.future[k] = offs
        self.tracks_key = tracks_key
        self.visibility_key = visibility_key if visibility_key in feats else None
        self.flow_camera_key = flow_camera_key
        if self.flow_window is not None:
            if tracks_key not in feats:
                raise FeatureError("flow_window needs a tracks feature", file=dataset.root,
                                   feature=tracks_key)
            if flow_camera_key is not None and (flow_camera_key not in feats
                                                or feats[flow_camera_key].shape != (4, 4)):
                raise FeatureError("flow_camera_key must be a [4, 4] pose feature",
                                   file=dataset.root, feature=flow_camera_key)

        self.has_video = any(k.startswith(K_.OBS_IMAGES + ".") and s.is_image
                             for k, s in feats.items())
        self.has_motion = K_.OBS_MOTION in feats
        self.has_action = action_key in feats
        self.has_available = K_.ACTION_AVAILABLE in feats
        self.has_embodiment = K_.EMBODIMENT in feats and feats[K_.EMBODIMENT].is_string

        eps = range(dataset.num_episodes) if episodes is None else list(episodes)
        lengths = dataset.episode_lengths
        self.episodes = np.asarray([int(e) for e in eps], dtype=np.int64)
        for e in self.episodes:
            if not 0 <= e < dataset.num_episodes:
                raise OutOfRangeError(f"episode {int(e)} out of range 0..{dataset.num_episodes - 1}")
        self._starts = np.concatenate([[0], np.cumsum(lengths[self.episodes])]).astype(np.int64)

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Sample ``i`` -> (episode index, frame within the episode)."""
        if not 0 <= i < len(self):
            raise OutOfRangeError(f"sample {i} out of range 0..{len(self) - 1}")
        j = int(np.searchsorted(self._starts, i, side="right")) - 1
        return int(self.episodes[j]), int(i - self._starts[j])

    def _tensor(self, key: str, arr: np.ndarray) -> torch.Tensor:
        # numpy, not torch: tiny torch ops pay thread-pool overhead in the main process
        spec = self.dataset.features[key]
        if spec.is_image:
            if spec.is_depth:
                return torch.from_numpy(arr[:, None].astype(np.float32) / np.float32(1000.0))
            chw = arr.transpose(0, 3, 1, 2)
            if self.image_dtype == "float32":
                out = np.ascontiguousarray(chw, dtype=np.float32)
                out /= np.float32(255.0)
                return torch.from_numpy(out)
            return torch.from_numpy(np.ascontiguousarray(chw))
        return torch.from_numpy(np.ascontiguousarray(arr))

    def _gather(self, ep: int, idx: np.ndarray, T: int, keys_: list[str]
                ) -> tuple[dict[str, np.ndarray], torch.Tensor]:
        pad = (idx < 0) | (idx >= T)
        data = self.dataset.episode_frames(ep, np.clip(idx, 0, T - 1), keys_)
        return data, torch.from_numpy(pad)

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, t = self.locate(int(i))
        ds = self.dataset
        T = ds.episode_length(ep)
        d = self.decimation
        out: dict[str, Any] = {}

        # context
        strings = [k for k in self.obs_keys if ds.features[k].is_string]
        tensors = [k for k in self.obs_keys if k not in strings]
        ctx = t - d * np.arange(self.context - 1, -1, -1, dtype=np.int64)
        if tensors:
            data, pad = self._gather(ep, ctx, T, tensors)
            for k in tensors:
                out[k] = self._tensor(k, data[k])
                out[keys.pad_key(k)] = pad.clone()
        now_keys = strings + [keys.TASK]
        if self.has_embodiment:
            now_keys.append(keys.EMBODIMENT)
        if self.has_available:
            now_keys.append(keys.ACTION_AVAILABLE)
        now = ds.episode_frames(ep, [t], now_keys)
        for k in strings:
            out[k] = str(now[k][0])
        out[keys.TASK] = str(now[keys.TASK][0])
        out[keys.EMBODIMENT] = (str(now[keys.EMBODIMENT][0]) if self.has_embodiment
                                else self.default_embodiment)

        # action chunk
        if self.action_key is not None:
            act = t + np.arange(self.horizon, dtype=np.int64)
            data, pad = self._gather(ep, act, T, [self.action_key])
            out[self.action_key] = self._tensor(self.action_key, data[self.action_key])
            out[keys.pad_key(self.action_key)] = pad

        # future targets
        for k, offs in self.future.items():
            data, pad = self._gather(ep, t + d * offs, T, [k])
            name = future_name(k)
            out[name] = self._tensor(k, data[k])
            out[keys.pad_key(name)] = pad

        # scene-flow window
        if self.flow_window is not None:
            idx = t + d * np.arange(self.flow_window, dtype=np.int64)
            ks = [self.tracks_key] + ([self.visibility_key] if self.visibility_key else [])
            data, pad = self._gather(ep, idx, T, ks)
            p = data[self.tracks_key].astype(np.float32)
            if self.flow_camera_key is not None:
                pose = ds.episode_frames(ep, [t], [self.flow_camera_key])[self.flow_camera_key][0]
                R, tr = pose[:3, :3].astype(np.float64), pose[:3, 3].astype(np.float64)
                p = ((p.astype(np.float64) - tr) @ R).astype(np.float32)
            out[keys.FUTURE_TRACKS] = torch.from_numpy(np.ascontiguousarray(p))
            out[keys.FUTURE_SCENE_FLOW] = torch.from_numpy(np.ascontiguousarray(p - p[:1]))
            out[keys.pad_key(keys.FUTURE_TRACKS)] = pad
            if self.visibility_key:
                out[keys.FUTURE_TRACKS_VISIBLE] = torch.from_numpy(
                    np.ascontiguousarray(data[self.visibility_key]))

        available = bool(now[keys.ACTION_AVAILABLE][0]) if self.has_available else True
        out[keys.MASK_VIDEO] = torch.tensor(self.has_video)
        out[keys.MASK_MOTION] = torch.tensor(self.has_motion)
        out[keys.MASK_ACTION] = torch.tensor(self.has_action and available)
        out[keys.EPISODE_INDEX] = torch.tensor(ep, dtype=torch.int64)
        out[keys.FRAME_INDEX] = torch.tensor(t, dtype=torch.int64)
        out[keys.INDEX] = torch.tensor(ds.episode_range(ep).start + t, dtype=torch.int64)
        return out


class MixedDataset(Dataset):
    """Concatenation of named, weighted sources: ``[(dataset, weight, name), ...]``.

    ``weight`` is the share of samples the source should get under :func:`mixed_sampler`
    (normalised to sum 1), independent of the source's size. Samples gain ``source``.
    """

    def __init__(self, sources: Sequence[tuple[Dataset, float, str]]):
        if not sources:
            raise ConfigError("MixedDataset needs at least one source")
        self.datasets: list[Dataset] = []
        self.names: list[str] = []
        weights = []
        for item in sources:
            if len(item) != 3:
                raise ConfigError(f"each source is (dataset, weight, name), got {item!r}")
            ds, w, name = item
            if not isinstance(name, str) or not name or name in self.names:
                raise ConfigError(f"source names must be unique non-empty strings, got {name!r}")
            if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w) or w <= 0:
                raise ConfigError(f"weight of source {name!r} must be a positive number, got {w!r}")
            if len(ds) == 0:
                raise ConfigError(f"source {name!r} is empty")
            self.datasets.append(ds)
            self.names.append(name)
            weights.append(float(w))
        total = sum(weights)
        self.weights = [w / total for w in weights]
        self.sizes = [len(ds) for ds in self.datasets]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(np.int64).tolist()

    def __len__(self) -> int:
        return self.offsets[-1]

    def locate(self, i: int) -> tuple[int, int]:
        """Sample ``i`` -> (source number, index within that source)."""
        if not 0 <= i < len(self):
            raise OutOfRangeError(f"sample {i} out of range 0..{len(self) - 1}")
        s = bisect.bisect_right(self.offsets, i) - 1
        return s, i - self.offsets[s]

    def __getitem__(self, i: int) -> dict[str, Any]:
        s, j = self.locate(int(i))
        sample = dict(self.datasets[s][j])
        sample[keys.SOURCE] = self.names[s]
        return sample

    def sample_weights(self) -> torch.Tensor:
        """Per-sample weights: source weight / source size (so sources get their weight)."""
        return torch.cat([torch.full((n,), w / n, dtype=torch.float64)
                          for w, n in zip(self.weights, self.sizes)])


def mixed_sampler(mixed: MixedDataset, num_samples: int,
                  generator: torch.Generator | None = None) -> WeightedRandomSampler:
    """Sampler (with replacement) drawing each source with its mixture weight."""
    return WeightedRandomSampler(mixed.sample_weights(), num_samples=int(num_samples),
                                 replacement=True, generator=generator)


def _is_image_key(k: str) -> bool:
    return k.startswith(keys.OBS_IMAGES + ".") or k.startswith(keys.FUTURE_PREFIX + "images.")


def _stack(tensors: list[torch.Tensor]) -> torch.Tensor:
    """``torch.stack``, via numpy for CPU tensors: torch's intra-op threads make a small
    stack 30x slower when the cores are busy (measured on the 2-core box)."""
    if all(t.device.type == "cpu" and not t.requires_grad for t in tensors):
        return torch.from_numpy(np.stack([t.numpy() for t in tensors]))
    return torch.stack(tensors)


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch samples whose keys may differ (sources with different modalities).

    Tensors are stacked (a sample lacking a key gets zeros of the others' shape and
    dtype; ``*_is_pad`` it lacks is True; ``mask.*`` it lacks is False); strings become
    lists (missing: ``""``). A sample lacking ``action`` / image keys / motion has its
    ``mask.action`` / ``mask.video`` / ``mask.motion`` set False.
    """
    if not samples:
        raise ConfigError("collate of an empty list")
    all_keys: list[str] = []
    seen: set[str] = set()
    for s in samples:
        for k in s:
            if k not in seen:
                seen.add(k)
                all_keys.append(k)
    for m in _MODALITY_MASKS:
        if m not in seen:
            all_keys.append(m)
            seen.add(m)
    B = len(samples)
    out: dict[str, Any] = {}
    for k in all_keys:
        vals = [s.get(k) for s in samples]
        present = [v for v in vals if v is not None]
        if not present:  # a modality mask nobody set
            out[k] = torch.zeros(B, dtype=torch.bool)
            continue
        if all(isinstance(v, str) for v in present):
            out[k] = [v if v is not None else "" for v in vals]
            continue
        tens = [v if isinstance(v, torch.Tensor) else torch.as_tensor(v) for v in present]
        ref = tens[0]
        for v in tens[1:]:
            if v.shape != ref.shape or v.dtype != ref.dtype:
                raise FeatureError(f"samples disagree: {tuple(ref.shape)} {ref.dtype} vs "
                                   f"{tuple(v.shape)} {v.dtype} (map keys or pick other keys)",
                                   feature=k)
        if len(present) == B:
            out[k] = _stack(tens)
            continue
        fill = k.endswith(keys.PAD_SUFFIX)
        filler = (torch.ones if fill else torch.zeros)(ref.shape, dtype=ref.dtype, device=ref.device)
        it = iter(tens)
        out[k] = _stack([next(it) if v is not None else filler for v in vals])
    for b, s in enumerate(samples):
        if keys.ACTION not in s and keys.ACTION in out:
            out[keys.MASK_ACTION][b] = False
        if keys.OBS_MOTION not in s and keys.OBS_MOTION in out:
            out[keys.MASK_MOTION][b] = False
        if any(_is_image_key(k) and k not in s for k in out):
            out[keys.MASK_VIDEO][b] = False
    return out
