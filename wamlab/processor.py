"""The processor from env observations to a policy's batch, and from its output to an env
action (:class:`ObservationAdapter`): what closed-loop evaluation and RISE's subtask
sequencing feed a policy.

The batch is built exactly as :class:`wamlab.data.windows.WindowDataset` +
:func:`wamlab.data.windows.collate` build a training batch from a dataset that
``wamlab collect`` recorded (frame ``t`` is the observation before action ``t``):

* ``observation.images.<cam>``: float32 ``[1, K, 3, H, W]`` in [0, 1] (``uint8 / 255``),
  from the env's uint8 ``[H, W, 3]`` render (the same renderer ``collect`` records);
* ``observation.depth.<cam>``: float32 metres ``[1, K, 1, H, W]``, rounded to mm first
  as the dataset's 16-bit PNGs store it;
* ``observation.state`` ``[1, K, S]`` (``World.state_vector``), ``observation.motion``
  ``[1, K, 22]`` (``MotionTracker``, canonical frame fixed at reset, as recorded),
  ``observation.environment_state`` (``wamlab.data.collect``'s privileged vector);
* ``<key>_is_pad`` ``[1, K]`` for each of them: context frames before the episode start
  repeat frame 0 and are True; ``task`` (the instruction, a list of one string),
  ``embodiment``, ``mask.video`` / ``mask.motion`` / ``mask.action`` and
  ``frame_index`` (the dataset bookkeeping ``episode_index`` / ``index`` are left out).

``K`` (context) and the stride ``d`` come from the policy config's ``context`` /
``decimation`` fields when it has them (default 1, as ``wamlab train`` builds its
windows). The checkpoint's normalizer is applied to the batch (``normalize``) and the
predicted action is mapped back with ``unnormalize``. The env is built with the
policy's cameras at ``image_size`` (default 64, ``wamlab collect``'s default: a
checkpoint does not record the image size of its data) and the action mode its
``action_dim`` implies (16: ``"joint"``, 17: ``"ee"``).

The per-frame conversion is written here (:func:`context_tensor`): ``WindowDataset`` has
it only as a method tied to a dataset's feature specs; the test suite checks that both
give identical tensors.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.data.features import depth_to_mm
from wamlab.data.normalize import Normalizer
from wamlab.errors import CheckpointError, ConfigError, MissingKeyError, PolicyInputError

__all__ = ["IDENTITY", "ObservationAdapter", "as_normalizer", "context_tensor"]

IDENTITY = ("identity", "none")  # normalizer= spellings for "no normalization"


def context_tensor(kind: str, frames: np.ndarray, image_dtype: str) -> torch.Tensor:
    """``[K, ...]`` dataset-layout frames -> the tensor ``WindowDataset`` yields for them.

    ``kind``: ``"rgb"`` (uint8 ``[K, H, W, 3]`` -> float32 ``[K, 3, H, W]`` in [0, 1], or
    uint8 with ``image_dtype="uint8"``), ``"depth"`` (uint16 mm ``[K, H, W]`` -> float32
    metres ``[K, 1, H, W]``) or ``"array"`` (as is).
    """
    if kind == "depth":
        return torch.from_numpy(frames[:, None].astype(np.float32) / np.float32(1000.0))
    if kind == "rgb":
        chw = frames.transpose(0, 3, 1, 2)
        if image_dtype == "float32":
            out = np.ascontiguousarray(chw, dtype=np.float32)
            out /= np.float32(255.0)
            return torch.from_numpy(out)
        return torch.from_numpy(np.ascontiguousarray(chw))
    return torch.from_numpy(np.ascontiguousarray(frames))


def as_normalizer(normalizer: Any) -> Any:
    """A ``Normalizer`` (or None for identity) from a Normalizer, its state dict, or "identity"."""
    if normalizer is None or (isinstance(normalizer, str) and normalizer.lower() in IDENTITY):
        return None
    if isinstance(normalizer, Mapping):
        try:
            return Normalizer.from_state_dict(normalizer)
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"normalization state is incomplete or invalid: {exc}") from None
    if hasattr(normalizer, "normalize") and hasattr(normalizer, "unnormalize"):
        return normalizer
    raise TypeError(f"normalizer must be a Normalizer, its state_dict(), 'identity' or None, "
                    f"got {type(normalizer).__name__}")


class ObservationAdapter:
    """Env observations -> the policy's training batch; predicted action -> env action.

    Args:
        input_keys: the observation keys the policy reads (``policy.input_keys()``;
            ``task`` is always provided).
        normalizer: a :class:`wamlab.data.Normalizer`, its ``state_dict()``, or None /
            ``"identity"``; applied to the batch and, inverted, to the action.
        context: ``K`` context frames; ``decimation``: their stride ``d`` (control steps).
        device: where the batch tensors go.
        image_dtype: ``"float32"`` ([0, 1], ``wamlab train``'s) or ``"uint8"``.
        embodiment: the ``embodiment`` entry of the batch.
        shapes: optional ``{key: per-frame shape}`` to check the env's frames against.

    Call :meth:`reset` at every episode start, then per control step ``batch =
    adapter(obs)`` (``extra``: per-frame arrays for keys the env observation lacks, e.g.
    ``observation.environment_state``) and ``env_action = adapter.action(policy_out)``.
    See the module docstring for the layout.
    """

    def __init__(self, input_keys: Sequence[str], *, normalizer: Any = None, context: int = 1,
                 decimation: int = 1, device: str | torch.device = "cpu", image_dtype: str = "float32",
                 embodiment: str = "robot", shapes: Mapping[str, Sequence[int]] | None = None) -> None:
        for name, v in (("context", context), ("decimation", decimation)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"ObservationAdapter: {name} must be an int >= 1, got {v!r}")
        if image_dtype not in ("float32", "uint8"):
            raise ConfigError(f"ObservationAdapter: image_dtype must be 'float32' or 'uint8', got {image_dtype!r}")
        self.keys = [k for k in input_keys if k != keys.TASK]
        for k in self.keys:
            self._source(k)  # ValueError for keys no env observation provides
        self.normalizer = as_normalizer(normalizer)
        self.context = context
        self.decimation = decimation
        self.device = torch.device(device)
        self.image_dtype = image_dtype
        self.embodiment = embodiment
        self.shapes = {k: tuple(v) for k, v in (shapes or {}).items()}
        self.reset()

    @classmethod
    def for_policy(cls, policy: Any, normalizer: Any = None, **kwargs: Any) -> ObservationAdapter:
        """The adapter of ``policy``: its input keys, device, input sizes and observation
        history (``context``, ``decimation`` = :meth:`~wamlab.policy.Policy.observation_history`,
        the frames and stride its training windows hold)."""
        cfg = policy.config
        frames, stride = policy.observation_history()
        kwargs.setdefault("context", frames)
        kwargs.setdefault("decimation", stride)
        try:
            kwargs.setdefault("device", next(policy.parameters()).device)
        except StopIteration:
            pass
        shapes = {}
        if getattr(cfg, "state_dim", 0):
            shapes[keys.OBS_STATE] = (int(cfg.state_dim),)
        kwargs.setdefault("shapes", shapes)
        return cls(policy.input_keys(), normalizer=normalizer, **kwargs)

    # -- what the env must provide
    @staticmethod
    def _source(key: str) -> tuple[str, str | None]:
        """(kind, camera) of an observation key: rgb / depth / state / motion / extra."""
        img, dep = keys.OBS_IMAGES + ".", keys.OBS_DEPTH + "."
        if key.startswith(img):
            return "rgb", key[len(img):]
        if key.startswith(dep):
            return "depth", key[len(dep):]
        if key == keys.OBS_STATE:
            return "state", None
        if key == keys.OBS_MOTION:
            return "motion", None
        if key == keys.OBS_ENV_STATE:
            return "extra", None
        raise PolicyInputError(f"ObservationAdapter: the policy reads {key!r}, which closed-loop rollouts do not "
                         f"provide (supported: {keys.OBS_IMAGES}.<cam>, {keys.OBS_DEPTH}.<cam>, "
                         f"{keys.OBS_STATE}, {keys.OBS_MOTION}, {keys.OBS_ENV_STATE})")

    @property
    def cameras(self) -> list[str]:
        """Cameras whose RGB the policy reads."""
        return [self._source(k)[1] for k in self.keys if self._source(k)[0] == "rgb"]

    @property
    def depth_cameras(self) -> list[str]:
        """Cameras whose depth the policy reads (the env must render depth)."""
        return [self._source(k)[1] for k in self.keys if self._source(k)[0] == "depth"]

    @property
    def needs_env_state(self) -> bool:
        return keys.OBS_ENV_STATE in self.keys

    # -- per episode / per step
    def reset(self) -> None:
        """Forget the history (call at every episode start)."""
        self._first: dict[str, np.ndarray] | None = None
        self._recent: deque[dict[str, np.ndarray]] = deque(maxlen=self.decimation * (self.context - 1) + 1)
        self.t = -1  # index of the newest frame

    def frame(self, obs: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> dict[str, np.ndarray]:
        """One env observation in the dataset's per-frame layout (uint8 HWC RGB, uint16 mm depth, ...)."""
        out: dict[str, np.ndarray] = {}
        for k in self.keys:
            kind, cam = self._source(k)
            if kind == "rgb":
                images = obs.get("images", {})
                if cam not in images:
                    raise MissingKeyError(f"ObservationAdapter: the policy reads {k!r} but the env renders no camera "
                                   f"{cam!r} (it renders: {sorted(images)})")
                out[k] = np.asarray(images[cam], dtype=np.uint8)
            elif kind == "depth":
                depth = obs.get("depth", {})
                if cam not in depth:
                    raise MissingKeyError(f"ObservationAdapter: the policy reads {k!r} but the env gives no depth of "
                                   f"camera {cam!r} (build it with depth=True and that camera)")
                out[k] = depth_to_mm(depth[cam])
            elif kind in ("state", "motion"):
                if kind not in obs:
                    raise MissingKeyError(f"ObservationAdapter: the policy reads {k!r} but the observation has no "
                                   f"{kind!r} (the human embodiment has no state)")
                out[k] = np.asarray(obs[kind], dtype=np.float32)
            else:
                if extra is None or k not in extra:
                    raise MissingKeyError(f"ObservationAdapter: the policy reads {k!r}; pass it in extra=")
                out[k] = np.asarray(extra[k], dtype=np.float32)
            want = self.shapes.get(k)
            if want is not None and tuple(out[k].shape) != want:
                raise PolicyInputError(f"ObservationAdapter: the env gives {k!r} of shape {tuple(out[k].shape)}, "
                                 f"the policy was built for {want}")
        return out

    def push(self, obs: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> None:
        """Append one observation to the history."""
        f = self.frame(obs, extra)
        if self._first is None:
            self._first = f
        self._recent.append(f)
        self.t += 1

    def batch(self, instruction: str = "") -> dict[str, Any]:
        """The (normalized) batch of size 1 for the newest frame (after :meth:`push`)."""
        if self._first is None:
            raise RuntimeError("ObservationAdapter.batch: push an observation first")
        K, d, t = self.context, self.decimation, self.t
        idx = t - d * np.arange(K - 1, -1, -1, dtype=np.int64)  # WindowDataset's context frames
        pad = idx < 0
        oldest = t - (len(self._recent) - 1)
        frames = [self._first if i < 0 else self._recent[int(i) - oldest] for i in idx]
        out: dict[str, Any] = {}
        for k in self.keys:
            kind = self._source(k)[0]
            kind = kind if kind in ("rgb", "depth") else "array"
            x = context_tensor(kind, np.stack([f[k] for f in frames]), self.image_dtype)
            out[k] = x.unsqueeze(0).to(self.device)
            out[keys.pad_key(k)] = torch.from_numpy(pad.copy()).unsqueeze(0).to(self.device)
        out[keys.TASK] = [str(instruction)]
        out[keys.EMBODIMENT] = [self.embodiment]
        out[keys.MASK_VIDEO] = torch.tensor([True], device=self.device)  # the env always renders
        out[keys.MASK_MOTION] = torch.tensor([True], device=self.device)
        out[keys.MASK_ACTION] = torch.tensor([self.embodiment == "robot"], device=self.device)
        out[keys.FRAME_INDEX] = torch.tensor([t], dtype=torch.int64, device=self.device)
        return self.normalizer.normalize(out) if self.normalizer is not None else out

    def __call__(self, obs: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """:meth:`push` then :meth:`batch` (instruction from ``obs["instruction"]``)."""
        self.push(obs, extra)
        return self.batch(str(obs.get("instruction", "")))

    def action(self, action: torch.Tensor) -> np.ndarray:
        """Policy output ``[1, A]`` (or ``[A]``, normalized) -> float64 env action ``[A]``."""
        a = action.detach()
        if a.ndim == 1:
            a = a.unsqueeze(0)
        if a.ndim != 2 or a.shape[0] != 1:
            raise PolicyInputError(f"ObservationAdapter.action: expected [1, A], got {tuple(action.shape)}")
        if self.normalizer is not None:
            a = self.normalizer.unnormalize({keys.ACTION: a})[keys.ACTION]
        return a[0].to(dtype=torch.float64, device="cpu").numpy()
