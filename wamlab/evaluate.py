"""Closed-loop evaluation: rollouts of a policy in :class:`~wamlab.sim.env.WamEnv`.

``evaluate(policy, task, episodes=N)`` runs ``N`` episodes of ``task`` and reports

* **SR**, success rate: the fraction of episodes in which every subtask was done;
* **TP**, task progress (FLOMO §4.1): per episode the fraction of the *ordered* subtasks
  completed before failure, averaged over episodes; an episode that fails at subtask
  ``k`` of ``S`` (1-based: subtasks ``1..k-1`` done) scores ``(k - 1) / S``, a success 1
  (:func:`task_progress`);
* the **per-subtask success table** (MIMO Table I, LaST Table V): for each subtask ``k``
  the fraction of episodes in which it was completed. Subtasks are latched in order
  (``wamlab.sim.tasks``), so the column for ``k`` counts episodes that got at least that
  far and the last column equals SR;
* steps per episode, the **inference latency** of ``policy.select_action`` per control
  step, min / avg / max in ms over every call of every episode (MIMO Table III; with an
  action queue most calls only pop a queued action, the calls that predict a chunk are
  the max), and the policy's trainable **parameter count**.

Episodes and seeds
------------------
Episode ``i`` builds a fresh env (as ``wamlab collect`` builds a fresh ``World`` per
attempt), resets it with ``seed + i`` and seeds Python's, NumPy's and torch's global
RNGs with ``wamlab.train.mix_seed(seed, i)`` (for policies that sample, e.g. flow
noise). Nothing carries over between episodes, so each episode's result depends only on
``(policy, task, settings, seed + i)``, not on ``workers`` or on which process ran it.
With ``workers > 1`` episodes run in ``spawn`` processes (one torch thread each); the
policy travels as its checkpoint path, or as ``(name, config, state_dict)`` for a policy
object, and the normalizer as its ``state_dict()``. Latency is measured in whichever
process ran the episode (the only field that differs between runs).

An episode ends at success (``terminated``), at the step limit (``max_steps``, default
the task's), at a divergence of the simulation (``error``), at a non-finite action
(``error``), or, for the scripted expert, ``SETTLE_STEPS`` steps after its plan finished
(as in ``wamlab.data.collect.rollout``).

Inputs the policy sees (:class:`ObservationAdapter`)
----------------------------------------------------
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

The per-frame conversion is written here (``_context_tensor``): ``WindowDataset`` has
it only as a method tied to a dataset's feature specs; the test suite checks that both
give identical tensors.

The scripted expert
-------------------
``policy="expert"`` evaluates the task's scripted expert (``wamlab.sim.experts``, with
privileged state) through the same loop, env and metrics: the reference row of the
table. It runs as the env's autopilot, so its action is applied exactly as ``wamlab
collect`` applies it (unclipped float64; clipping to the float32 action bounds moves
targets that sit on a joint limit by ~1e-8, and that alone changes the outcome of some
episodes: the simulation is chaotic), and its SR equals the success rate of the data
collection for the same seeds. The time of ``Expert.act`` (``act_human`` for the human
embodiment, where only the expert can be evaluated) is its latency.

Live views (``workers = 1`` only)
---------------------------------
``live="meshcat"`` mirrors every episode's world into meshcat (a server on 127.0.0.1,
or the visualizer passed as ``vis``) and streams the poses after each control step, with
markers on the current subtask's targets (``wamlab.sim.view``). ``live="rerun"`` starts a
Rerun web viewer on 127.0.0.1 (``wamlab.viz.rerun_log.serve_viewer``) and logs each
episode (camera images, motion, actions, subtask changes) under ``episode_XXX/`` when it
ends; ``rerun_save="file.rrd"`` writes the same recording to a file (with or without a
live view).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import random
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.errors import (
    CheckpointError,
    CheckpointNotFoundError,
    ConfigError,
    MissingKeyError,
    PolicyInputError,
)

__all__ = [
    "EXPERT",
    "SETTLE_STEPS",
    "EpisodeRecord",
    "EvalResult",
    "ObservationAdapter",
    "evaluate",
    "eval_cli",
    "format_table",
    "load_for_eval",
    "subtask_success",
    "task_progress",
    "wilson_interval",
    "within_noise",
]

log = logging.getLogger(__name__)

EXPERT = "expert"
SETTLE_STEPS = 5  # steps after the expert's plan finishes (= wamlab.data.collect.SETTLE_STEPS)
IDENTITY = ("identity", "none")  # normalizer= spellings for "no normalization"
_ACTION_MODES = {16: "joint", 17: "ee"}  # action_dim -> WamEnv action mode


# ----------------------------------------------------------------------------------
# metrics


def task_progress(subtasks_done: Sequence[bool]) -> float:
    """Task progress TP of one episode (FLOMO §4.1): completed ordered subtasks / S.

    Only the ordered prefix counts (subtasks completed *before failure*): an episode that
    fails at subtask ``k`` of ``S`` (``k`` 1-based, ``done = [True] * (k-1) + [False] *
    (S-k+1)``) scores ``(k - 1) / S``; a success (all done) scores 1.
    """
    done = [bool(x) for x in subtasks_done]
    if not done:
        raise ValueError("task_progress: the task has no subtasks")
    k = 0
    while k < len(done) and done[k]:
        k += 1
    return k / len(done)


def subtask_success(episodes_done: Sequence[Sequence[bool]]) -> list[float]:
    """Per-subtask success: for each subtask, the fraction of episodes that completed it."""
    rows = [[bool(x) for x in d] for d in episodes_done]
    if not rows:
        return []
    n = len(rows[0])
    if any(len(r) != n for r in rows):
        raise ValueError(f"subtask_success: episodes have different numbers of subtasks: "
                         f"{sorted({len(r) for r in rows})}")
    return [sum(r[k] for r in rows) / len(rows) for k in range(n)]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(lo, hi)`` of a success rate of ``successes`` out of ``n`` trials.

    The bounds are the two solutions ``p`` of ``|k/n - p| = z * sqrt(p (1 - p) / n)``
    (``z = 1.96``: 95 %), in closed form ``(p_hat + z^2/2n -+ z sqrt(p_hat (1 - p_hat)/n +
    z^2/4n^2)) / (1 + z^2/n)``. Unlike the normal approximation it stays inside [0, 1]
    and is not empty at 0 or n successes (0 of 10: ``(0, 0.2775)``).
    """
    for name, v in (("successes", successes), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ConfigError(f"wilson_interval: {name} must be an int, got {v!r}")
    if n < 1 or not 0 <= successes <= n:
        raise ConfigError(f"wilson_interval: need n >= 1 and 0 <= successes <= n, got successes={successes}, n={n}")
    if not (isinstance(z, int | float) and not isinstance(z, bool) and z > 0 and np.isfinite(z)):
        raise ConfigError(f"wilson_interval: z must be a positive finite number, got {z!r}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, float(center - half))
    hi = 1.0 if successes == n else min(1.0, float(center + half))
    return lo, hi


def within_noise(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two intervals ``(lo, hi)`` overlap (closed intervals; touching counts).

    A comparison of two rates whose intervals overlap is reported as "within noise", never
    as a difference; a rate against a fixed threshold ``t`` is the interval ``(t, t)``.
    """
    (alo, ahi), (blo, bhi) = (tuple(map(float, x)) for x in (a, b))
    for lo, hi in ((alo, ahi), (blo, bhi)):
        if not lo <= hi:
            raise ConfigError(f"within_noise: an interval needs lo <= hi, got ({lo}, {hi})")
    return alo <= bhi and blo <= ahi


# ----------------------------------------------------------------------------------
# observation adapter


def _context_tensor(kind: str, frames: np.ndarray, image_dtype: str) -> torch.Tensor:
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


def _as_normalizer(normalizer: Any) -> Any:
    """A ``Normalizer`` (or None for identity) from a Normalizer, its state dict, or "identity"."""
    if normalizer is None or (isinstance(normalizer, str) and normalizer.lower() in IDENTITY):
        return None
    if isinstance(normalizer, Mapping):
        from wamlab.data.normalize import Normalizer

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
        self.normalizer = _as_normalizer(normalizer)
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
        from wamlab.data.features import depth_to_mm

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
            x = _context_tensor(kind, np.stack([f[k] for f in frames]), self.image_dtype)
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


# ----------------------------------------------------------------------------------
# loading


def _checkpoint_dir(path: str | os.PathLike) -> Path:
    """``path`` if it is a checkpoint folder; for a run folder its best checkpoint
    (lowest held-out loss, :func:`wamlab.train.best_checkpoint`) when it has one, else
    its newest step checkpoint."""
    from wamlab.train import best_checkpoint, latest_checkpoint

    path = Path(path)
    if not path.exists():
        raise CheckpointNotFoundError(f"checkpoint not found: {path}")
    if (path / "model.safetensors").is_file():
        return path
    latest = best_checkpoint(path) or latest_checkpoint(path)
    if latest is None:
        raise CheckpointNotFoundError(f"no wamlab checkpoint in {path} (expected model.safetensors there or "
                                f"checkpoints/step_*/ below it)")
    return latest


def load_for_eval(path: str | os.PathLike, *, device: str | torch.device | None = None, use_ema: bool = True,
                  config_overrides: Mapping[str, Any] | None = None, normalizer: Any = None,
                  ) -> tuple[Any, Any, Path]:
    """``(policy, normalizer, checkpoint dir)`` from a train output folder or checkpoint dir.

    The policy comes from :func:`wamlab.train.load_policy` (eval mode, EMA weights when
    saved); ``device`` None is CUDA when available. ``normalizer`` None takes the
    checkpoint's stats and raises ValueError naming the checkpoint when it has none (pass
    ``"identity"`` for a policy trained without normalization, or a Normalizer / state
    dict to override). A checkpoint of a policy that is not registered raises ValueError
    naming the checkpoint and the policy.
    """
    from wamlab.io import load_json
    from wamlab.policy import policy_class, policy_names, resolve_device
    from wamlab.train import load_policy

    ckpt = _checkpoint_dir(path)
    try:
        config = load_json(ckpt / "config.json")
    except CheckpointNotFoundError:
        raise CheckpointNotFoundError(f"checkpoint {ckpt} has no config.json") from None
    rec = config.get("policy") if isinstance(config, Mapping) else None
    if not isinstance(rec, Mapping) or "name" not in rec:
        raise CheckpointError(f"checkpoint {ckpt}: config.json has no 'policy' record (not written by wamlab.train)")
    name = rec["name"]
    try:
        policy_class(name)
    except ValueError:
        raise CheckpointError(f"checkpoint {ckpt} was written by policy {name!r}, which is not a known policy "
                         f"(known: {', '.join(policy_names()) or 'none'})") from None
    if normalizer is None:
        extra_path = ckpt / "extra.json"
        extra = load_json(extra_path) if extra_path.is_file() else {}
        state = extra.get("normalization") if isinstance(extra, Mapping) else None
        if state is None:
            raise CheckpointError(
                f"checkpoint {ckpt} has no normalization stats ({extra_path.name} 'normalization' is "
                f"{'missing' if not isinstance(extra, Mapping) or 'normalization' not in extra else 'null'}): "
                f"the policy's inputs and actions cannot be mapped to and from its training scale; pass "
                f"normalizer='identity' (wamlab eval --no-normalization) if it was trained on raw values")
        try:
            normalizer = _as_normalizer(state)
        except ValueError as exc:
            raise CheckpointError(f"checkpoint {ckpt}: {exc}") from None
    else:
        normalizer = _as_normalizer(normalizer)
    dev = resolve_device("auto" if device is None else device)
    policy, _ = load_policy(ckpt, use_ema=use_ema, device=dev, config_overrides=config_overrides)
    return policy, normalizer, ckpt


# ----------------------------------------------------------------------------------
# results


@dataclasses.dataclass
class EpisodeRecord:
    """One rollout. ``latency_*`` are over this episode's ``select_action`` calls (ms)."""

    index: int
    seed: int
    success: bool
    progress: float
    steps: int
    subtasks_done: list[bool]
    subtask_done_steps: list[int | None]
    error: str | None = None
    instruction: str = ""
    params: dict[str, Any] = dataclasses.field(default_factory=dict)
    action_digest: str = ""  # BLAKE2b of the executed actions (float64 bytes), for reproducibility checks
    latency_calls: int = 0
    latency_sum_ms: float = 0.0
    latency_min_ms: float | None = None
    latency_max_ms: float | None = None
    wall_s: float = 0.0

    def outcome(self) -> dict[str, Any]:
        """The deterministic part (everything but timing)."""
        d = dataclasses.asdict(self)
        for k in ("latency_sum_ms", "latency_min_ms", "latency_max_ms", "wall_s"):
            d.pop(k)
        return d


def _num(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


@dataclasses.dataclass
class EvalResult:
    """Outcome of :func:`evaluate`: per-episode records plus what produced them."""

    policy: str
    task: str
    episodes: list[EpisodeRecord]
    subtask_kinds: list[str]
    subtask_names: list[str]
    seed: int = 0
    embodiment: str = "robot"
    randomize: list[str] = dataclasses.field(default_factory=list)
    max_steps: int | None = None
    image_size: int = 64
    action_mode: str | None = None
    workers: int = 1
    num_parameters: int | None = None
    checkpoint: str | None = None
    policy_config: dict[str, Any] | None = None
    wall_s: float = 0.0

    # -- metrics
    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def success_interval(self) -> tuple[float, float]:
        """Wilson 95 % interval of :attr:`success_rate` (:func:`wilson_interval`); NaNs for no episodes."""
        if not self.n:
            return float("nan"), float("nan")
        return wilson_interval(sum(bool(e.success) for e in self.episodes), self.n)

    @property
    def task_progress(self) -> float:
        return sum(e.progress for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def subtask_success(self) -> list[float]:
        return subtask_success([e.subtasks_done for e in self.episodes])

    @property
    def mean_steps(self) -> float:
        return sum(e.steps for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def latency_ms(self) -> dict[str, float | int | None]:
        """``{"min", "avg", "max", "calls"}`` over every ``select_action`` call (ms)."""
        calls = sum(e.latency_calls for e in self.episodes)
        if not calls:
            return {"min": None, "avg": None, "max": None, "calls": 0}
        mins = [e.latency_min_ms for e in self.episodes if e.latency_min_ms is not None]
        maxs = [e.latency_max_ms for e in self.episodes if e.latency_max_ms is not None]
        return {"min": min(mins), "avg": sum(e.latency_sum_ms for e in self.episodes) / calls,
                "max": max(maxs), "calls": calls}

    def subtask_labels(self, kinds: bool = True) -> list[str]:
        """Column names ``S1 pick``, ``S2 place``, ... (``kinds=False``: ``S1``, ``S2``, ...)."""
        return [f"S{i + 1} {k}" if kinds else f"S{i + 1}" for i, k in enumerate(self.subtask_kinds)]

    # -- tables
    def to_rows(self, per_episode: bool = False, *, kinds: bool = True) -> list[dict[str, Any]]:
        """Table rows: one summary row (default) or one row per episode.

        Summary columns: policy, task, episodes, SR, TP, one per subtask (its success
        fraction; named ``S<k> <kind>``, or ``S<k>`` with ``kinds=False``, which adds a
        ``subtasks`` column listing the kinds: for tables of several tasks), steps
        (mean), latency_min/avg/max_ms, params.
        """
        labels = self.subtask_labels(kinds)
        if per_episode:
            rows = []
            for e in self.episodes:
                row = {"policy": self.policy, "task": self.task, "episode": e.index, "seed": e.seed,
                       "success": e.success, "TP": e.progress}
                row.update({lab: bool(d) for lab, d in zip(labels, e.subtasks_done)})
                row.update({"steps": e.steps, "error": e.error or "",
                            "latency_avg_ms": e.latency_sum_ms / e.latency_calls if e.latency_calls else None,
                            "latency_max_ms": e.latency_max_ms})
                rows.append(row)
            return rows
        lat = self.latency_ms
        row = {"policy": self.policy, "task": self.task, "episodes": self.n,
               "SR": self.success_rate, "TP": self.task_progress}
        if not kinds:
            row["subtasks"] = ", ".join(self.subtask_kinds)
        row.update(dict(zip(labels, self.subtask_success)))
        row.update({"steps": self.mean_steps, "latency_min_ms": lat["min"], "latency_avg_ms": lat["avg"],
                    "latency_max_ms": lat["max"], "params": self.num_parameters})
        return [row]

    def summary(self) -> str:
        """A few human-readable lines (SR, TP, per-subtask success, latency, parameters)."""
        lat = self.latency_ms
        wins = sum(e.success for e in self.episodes)
        errors = [e for e in self.episodes if e.error]
        lines = [
            f"{self.policy} on {self.task} ({self.embodiment}, randomize {','.join(self.randomize) or 'none'}): "
            f"{self.n} episode{'s' if self.n != 1 else ''}, seeds {self.seed}..{self.seed + self.n - 1}",
            f"  SR {self.success_rate:.3f} ({wins}/{self.n})   TP {self.task_progress:.3f}   "
            f"steps {self.mean_steps:.1f}",
        ]
        for lab, name, s in zip(self.subtask_labels(), self.subtask_names, self.subtask_success):
            lines.append(f"  {lab:<20} {s:.3f}   {name}")
        lines.append(f"  latency select_action: min {_num(lat['min'])} / avg {_num(lat['avg'])} / "
                     f"max {_num(lat['max'])} ms over {lat['calls']} calls;   params "
                     + (f"{self.num_parameters:,}" if self.num_parameters is not None else "-"))
        if errors:
            lines.append(f"  {len(errors)} episode(s) ended with an error, e.g. episode {errors[0].index}: "
                         f"{errors[0].error}")
        lines.append(f"  wall {self.wall_s:.1f} s ({self.workers} worker{'s' if self.workers != 1 else ''})")
        return "\n".join(lines)

    # -- JSON
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        lat = self.latency_ms
        d["metrics"] = {"success_rate": self.success_rate, "success_interval": list(self.success_interval),
                        "task_progress": self.task_progress,
                        "subtask_success": dict(zip(self.subtask_labels(), self.subtask_success)),
                        "mean_steps": self.mean_steps, "latency_ms": lat}
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EvalResult:
        d = {k: v for k, v in data.items() if k != "metrics"}
        d["episodes"] = [EpisodeRecord(**e) for e in d.get("episodes", [])]
        return cls(**d)

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as JSON, atomically (:func:`wamlab.io.save_json`)."""
        from wamlab.io import save_json

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_json(path, self.to_dict())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EvalResult:
        from wamlab.io import load_json

        return cls.from_dict(load_json(path))


def format_table(results: Sequence[EvalResult] | EvalResult, *, digits: int = 2) -> str:
    """Markdown table of the summary rows of several results (union of their columns).

    Results of one task get ``S<k> <kind>`` subtask columns; of several tasks ``S1``,
    ``S2``, ... and a ``subtasks`` column with each task's kinds.
    """
    if isinstance(results, EvalResult):
        results = [results]
    kinds = len({tuple(r.subtask_kinds) for r in results}) <= 1
    rows = [r for res in results for r in res.to_rows(kinds=kinds)]
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    # subtask columns (of every task) between TP and steps
    head = [c for c in cols if c in ("policy", "task", "episodes", "SR", "TP", "subtasks")]
    subs = [c for c in cols if c[:1] == "S" and c[1:2].isdigit()]
    cols = head + subs + [c for c in cols if c not in head and c not in subs]

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        if isinstance(v, int) and v >= 10000:
            return f"{v:,}"
        return str(v)

    out = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    out += ["| " + " | ".join(cell(r.get(c)) if c in r else "" for c in cols) + " |" for r in rows]
    return "\n".join(out)


# ----------------------------------------------------------------------------------
# actors: what picks the action in the loop


class _ExpertActor:
    """The task's scripted expert (privileged state) behind the policy loop.

    It runs as the env's autopilot, which applies the expert's action exactly as
    ``wamlab collect`` does (``World.apply_action``, unclipped float64): clipping to the
    float32 action bounds moves joint targets that sit on a limit by ~1e-8, and the
    simulation is chaotic enough for that to change some episodes. ``Expert.act`` (or
    ``act_human``) is timed as the latency.
    """

    name = EXPERT
    num_parameters = None
    autopilot = True

    def __init__(self, human: bool) -> None:
        self.human = human
        self.expert = None
        self.last_ms: float | None = None

    def env_kwargs(self) -> dict[str, Any]:
        return {"cameras": ("head",), "depth": False, "action_mode": None}

    def reset(self, env, obs, info) -> None:
        self.expert = env.expert  # made by env.reset (autopilot); the env steps it
        method = "act_human" if self.human else "act"
        inner = getattr(self.expert, method)

        def timed(world):
            t0 = time.perf_counter_ns()
            out = inner(world)
            self.last_ms = (time.perf_counter_ns() - t0) / 1e6
            return out

        setattr(self.expert, method, timed)

    @property
    def finished(self) -> bool:
        return bool(self.expert is not None and self.expert.done)

    def act(self, env, obs, info) -> None:
        return None  # the autopilot acts inside env.step


class _PolicyActor:
    """A policy plus its :class:`ObservationAdapter`."""

    autopilot = False
    finished = False

    def __init__(self, policy, normalizer, embodiment: str = "robot") -> None:
        self.last_ms: float | None = None
        self.policy = policy
        self.name = policy.name
        self.num_parameters = int(policy.num_parameters())
        self.adapter = ObservationAdapter.for_policy(policy, normalizer, embodiment=embodiment)
        self.device = self.adapter.device
        dim = int(policy.config.action_dim)
        if dim not in _ACTION_MODES:
            raise ConfigError(f"policy {policy.name!r} has action_dim {dim}; the robot's actions are 16 "
                             f"('joint' mode) or 17 ('ee' mode)")
        self.action_mode = _ACTION_MODES[dim]

    def env_kwargs(self) -> dict[str, Any]:
        cams = tuple(dict.fromkeys(self.adapter.cameras + self.adapter.depth_cameras)) or ("head",)
        return {"cameras": cams, "depth": bool(self.adapter.depth_cameras), "action_mode": self.action_mode}

    def reset(self, env, obs, info) -> None:
        if env.action_space.shape != (self.policy.config.action_dim,):
            raise ConfigError(f"policy {self.name!r} predicts {self.policy.config.action_dim} actions, the env "
                             f"takes {env.action_space.shape}")
        self.policy.reset()
        self.adapter.reset()

    def act(self, env, obs, info) -> np.ndarray:
        extra = None
        if self.adapter.needs_env_state:
            from wamlab.data.collect import _env_state  # the recorded privileged vector (one home)

            extra = {keys.OBS_ENV_STATE: _env_state(env.world, info["privileged"])}
        batch = self.adapter(obs, extra)
        cuda = self.device.type == "cuda"
        t0 = time.perf_counter_ns()
        with torch.inference_mode():
            out = self.policy.select_action(batch)
        if cuda:
            torch.cuda.synchronize(self.device)
        self.last_ms = (time.perf_counter_ns() - t0) / 1e6
        return self.adapter.action(out)


# ----------------------------------------------------------------------------------
# one episode


@dataclasses.dataclass(frozen=True)
class _RunConfig:
    task: str
    embodiment: str
    randomize: tuple[str, ...]
    max_steps: int | None
    image_size: int
    seed: int


def _seed_globals(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - policies may draw from the global RNGs
    torch.manual_seed(seed)


def _make_env(actor, rc: _RunConfig):
    from wamlab.sim.env import WamEnv

    kw = actor.env_kwargs()
    return WamEnv(rc.task, embodiment=rc.embodiment, action_mode=kw["action_mode"], randomize=rc.randomize,
                  cameras=kw["cameras"], image_size=rc.image_size, depth=kw["depth"], max_steps=rc.max_steps,
                  autopilot=actor.autopilot)


def _run_episode(actor, rc: _RunConfig, index: int, hooks: Any = None) -> EpisodeRecord:
    from wamlab.train import mix_seed

    t_start = time.perf_counter()
    seed = rc.seed + index
    _seed_globals(mix_seed(rc.seed, index))
    env = _make_env(actor, rc)
    try:
        obs, info = env.reset(seed=seed)
        actor.reset(env, obs, info)
        if hooks is not None:
            hooks.reset(index, env)
        lat: list[float] = []
        digest = hashlib.blake2b(digest_size=16)
        steps, error, settle = 0, None, None
        while True:
            actor.last_ms = None  # set by the policy's act, or by the expert inside env.step
            action = actor.act(env, obs, info)
            if action is not None and not np.isfinite(action).all():
                error = f"the policy produced a non-finite action at step {steps}"
                break
            if hooks is not None:
                hooks.frame(env, obs)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            if actor.last_ms is not None:
                lat.append(actor.last_ms)
            applied = info.get("action", action)  # the autopilot reports what it applied
            if applied is not None:
                digest.update(np.asarray(applied, np.float64).tobytes())
            if hooks is not None:
                hooks.step(env, applied)
            if info.get("error"):
                error = str(info["error"])
                break
            if terminated or truncated:
                break
            if actor.finished:  # the expert's plan is over: let objects settle, then stop
                settle = 0 if settle is None else settle + 1
                if settle >= SETTLE_STEPS:
                    break
        world = env.world
        done = [bool(x) for x in world.subtasks_done()]
        rec = EpisodeRecord(
            index=int(index), seed=int(seed), success=bool(world.success()) and error is None,
            progress=task_progress(done), steps=steps, subtasks_done=done,
            subtask_done_steps=[None if s is None else int(s) for s in world.subtask_done_steps()],
            error=error, instruction=str(world.instruction), action_digest=digest.hexdigest(),
            params={k: (v if isinstance(v, str | int | float | bool) or v is None else str(v))
                    for k, v in world.params.items()},
            latency_calls=len(lat), latency_sum_ms=float(sum(lat)),
            latency_min_ms=min(lat) if lat else None, latency_max_ms=max(lat) if lat else None,
        )
        if hooks is not None:
            hooks.end(index, env, rec)
    finally:
        env.close()
    rec.wall_s = time.perf_counter() - t_start
    return rec


# ----------------------------------------------------------------------------------
# live views


class _LiveHooks:
    """meshcat streaming and/or Rerun logging of the rollouts (main process only).

    Live viewers never stop the rollouts: a viewer that cannot be started, dies or stops
    answering gives one ``ViewerWarning`` and is dropped (meshcat through
    ``GuardedVisualizer``, Rerun through ``GuardedRecording``; any other exception of a live
    hook is caught the same way). The ``rerun_save`` file has a recording of its own whose
    errors do propagate: it is the user's output.
    """

    def __init__(self, live: str | None, rerun_save: str | os.PathLike | None, vis: Any,
                 say: Callable[[str], None], fps: float) -> None:
        self.live, self.say, self.fps = live, say, fps
        self.vis = vis
        self.view = self.markers = None
        self.rec = None  # the .rrd file (errors propagate)
        self.live_rec = None  # the live Rerun viewer (guarded)
        self.viewer = None
        self.frames: dict[str, list] | None = None
        if rerun_save is not None or live == "rerun":
            from wamlab.viz.rerun_log import open_recording

            if rerun_save is not None:
                self.rec = open_recording("wamlab-eval", save=rerun_save)
            if live == "rerun":
                self._live(self._start_rerun)

    def _live(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run a live-view step; on failure warn once and drop the live view."""
        if self.live is None:
            return None
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - a viewer fault must not stop the rollouts
            import warnings

            from wamlab.viz.rerun_log import ViewerWarning

            warnings.warn(f"live view {self.live!r} failed ({type(exc).__name__}: {exc}); "
                          "the evaluation continues without it", ViewerWarning, stacklevel=2)
            self.live = None
            self.view = self.markers = None
            self.live_rec = None
            return None

    def _start_rerun(self) -> None:
        import atexit

        from wamlab.viz.rerun_log import open_recording, serve_viewer, stop_viewer

        self.viewer, connect, web = serve_viewer()
        atexit.register(stop_viewer, self.viewer)  # it outlives evaluate(), not the process
        self.say(f"rerun: {web}")
        self.live_rec = open_recording("wamlab-eval", connect=connect, guard=True)
        self.live_rec.flush_timeout_s = 5.0  # per episode: a local viewer takes well under 1 s

    def _reset_meshcat(self, env) -> None:
        from wamlab.sim.view import _Markers, subtask_targets
        from wamlab.viz.meshcat_view import MeshcatView

        first = self.view is None
        self.view = MeshcatView(env.world.model, self.vis)
        self.vis = self.view.vis
        if first and hasattr(self.vis, "url"):
            self.say(f"meshcat: {self.view.url()}")
        self.markers = _Markers(self.view)
        self._targets = subtask_targets
        self._step_meshcat(env)

    def _step_meshcat(self, env) -> None:
        if self.view is not None and self.view.alive:
            self.view.update(env.world.data)
            self.markers.update(self._targets(env.world))

    def reset(self, index: int, env) -> None:
        if self.live == "meshcat":
            self._live(self._reset_meshcat, env)
        if self.rec is not None or self.live_rec is not None:
            self.frames = {}

    def frame(self, env, obs) -> None:
        if self.frames is None:
            return
        w = env.world
        put = self.frames.setdefault
        for cam, img in obs["images"].items():
            put(keys.image_key(cam), []).append(np.asarray(img))
        put(keys.OBS_MOTION, []).append(np.asarray(obs["motion"]))
        k = min(int(w.subtask_index()), len(w.subtasks) - 1)
        put(keys.SUBTASK_INDEX, []).append(k)
        put(keys.SUBTASK, []).append(w.subtask_instructions[k])

    def step(self, env, action=None) -> None:
        if self.frames is not None and action is not None:
            self.frames.setdefault(keys.ACTION, []).append(np.asarray(action, np.float32))
        if self.view is not None:
            self._live(self._step_meshcat, env)

    def end(self, index: int, env, rec: EpisodeRecord) -> None:
        if self.frames:
            from wamlab.viz.rerun_log import log_episode

            prefix = f"episode_{index:03d}"
            if self.rec is not None:
                log_episode(self.rec, self.frames, fps=self.fps, prefix=prefix)
            if self.live_rec is not None:
                frames = self.frames
                self._live(lambda: log_episode(self.live_rec, frames, fps=self.fps, prefix=prefix))
                self._live(self.live_rec.flush)  # a dead viewer shows here (guarded: warns once)
        self.frames = None

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
        if self.live_rec is not None:
            self._live(self.live_rec.flush)


# ----------------------------------------------------------------------------------
# workers

_WORKER: dict[str, Any] = {}


def _actor_from_spec(spec: Mapping[str, Any]):
    if spec["kind"] == EXPERT:
        return _ExpertActor(spec["embodiment"] == "human")
    if spec["kind"] == "checkpoint":
        policy, _, _ = load_for_eval(spec["path"], device=spec["device"], use_ema=spec["use_ema"],
                                     config_overrides=spec["config_overrides"], normalizer="identity")
    else:
        from wamlab.policy import make_policy

        policy = make_policy(spec["name"], spec["config"])
        policy.load_state_dict(spec["state_dict"])
        policy.eval()
    return _PolicyActor(policy, spec["normalizer"], spec["embodiment"])


def _worker_init(spec: Mapping[str, Any]) -> None:
    torch.set_num_threads(1)
    _WORKER["spec"] = spec
    _WORKER["actor"] = None


def _worker_episode(rc: _RunConfig, index: int) -> EpisodeRecord:
    if _WORKER.get("actor") is None:
        _WORKER["actor"] = _actor_from_spec(_WORKER["spec"])
    return _run_episode(_WORKER["actor"], rc, index)


# ----------------------------------------------------------------------------------
# evaluate


def _task_axes(task: str, randomize: Sequence[str] | str | None) -> tuple[str, ...]:
    from wamlab.sim.tasks import get_task
    from wamlab.sim.world import RANDOMIZATION_AXES

    try:
        spec = get_task(task)  # ValueError listing the known tasks
    except (ValueError, TypeError) as exc:
        raise ConfigError(str(exc)) from None
    if randomize is None:
        return tuple(spec.randomize)
    axes = (randomize,) if isinstance(randomize, str) else tuple(randomize)
    bad = [a for a in axes if a not in RANDOMIZATION_AXES]
    if bad:
        raise ConfigError(f"randomize: unknown axes {bad}; known: {list(RANDOMIZATION_AXES)}")
    return axes


def evaluate(
    policy: Any,
    task: str,
    *,
    episodes: int,
    seed: int = 0,
    normalizer: Any = None,
    workers: int = 1,
    embodiment: str = "robot",
    randomize: Sequence[str] | str | None = None,
    max_steps: int | None = None,
    live: str | None = None,
    rerun_save: str | os.PathLike | None = None,
    progress: bool = True,
    image_size: int = 64,
    device: str | torch.device | None = None,
    use_ema: bool = True,
    config_overrides: Mapping[str, Any] | None = None,
    vis: Any = None,
    log_fn: Callable[[str], None] = print,
) -> EvalResult:
    """Closed-loop rollouts of ``policy`` on ``task`` (see the module docstring).

    Args:
        policy: a :class:`wamlab.policy.Policy`, a train output folder / checkpoint dir,
            or ``"expert"`` (the task's scripted expert, the reference row).
        task: task name (``wamlab.sim.tasks.task_names()``).
        episodes: number of rollouts; episode ``i`` uses seed ``seed + i``.
        normalizer: None (a checkpoint's own stats; for a policy object: no
            normalization), ``"identity"``, a ``Normalizer`` or its ``state_dict()``.
        workers: processes (results do not depend on it).
        embodiment: ``"robot"``, or ``"human"`` (expert only).
        randomize: randomization axes (None: the task's own, as ``wamlab collect``).
        max_steps: step limit per episode (None: the task's).
        live: ``"meshcat"``, ``"rerun"`` or None (needs ``workers == 1``).
        rerun_save: also write the rollouts to this ``.rrd`` file (``workers == 1``).
        progress: tqdm progress bar.
        image_size: rendered image size (the data's; ``wamlab collect`` default 64).
        device: for a checkpoint path (None: CUDA when available).
        use_ema, config_overrides: for a checkpoint path (``wamlab.train.load_policy``),
            e.g. ``{"n_action_steps": 1, "temporal_ensemble_m": 0.01}``.
        vis: a meshcat(-like) visualizer for ``live="meshcat"`` (default: start one).
        log_fn: where URLs of live views are printed.
    """
    t0 = time.perf_counter()
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"episodes must be an int >= 1, got {episodes!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an int >= 1, got {workers!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
    if live not in (None, "meshcat", "rerun"):
        raise ConfigError(f"live must be 'meshcat', 'rerun' or None, got {live!r}")
    if (live is not None or rerun_save is not None) and workers != 1:
        raise ConfigError("live views and rerun_save run in this process: use workers=1")
    if embodiment not in ("robot", "human"):
        raise ConfigError(f"embodiment must be 'robot' or 'human', got {embodiment!r}")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ConfigError(f"max_steps must be a positive int or None, got {max_steps!r}")
    axes = _task_axes(task, randomize)
    if device is not None and not isinstance(device, torch.device):
        from wamlab.bounds import check_device

        check_device(device, "device")

    from wamlab.policy import Policy
    from wamlab.sim.tasks import get_task

    checkpoint = None
    restore_training = None
    if isinstance(policy, str) and policy == EXPERT:
        actor = _ExpertActor(embodiment == "human")
        spec: dict[str, Any] = {"kind": EXPERT, "embodiment": embodiment}
        policy_config = None
    else:
        if embodiment == "human":
            raise ConfigError("the human embodiment has no robot actions: only policy='expert' can be evaluated on it")
        if isinstance(policy, str | os.PathLike):
            pol, norm, ckpt = load_for_eval(policy, device=device, use_ema=use_ema,
                                            config_overrides=config_overrides, normalizer=normalizer)
            checkpoint = os.fspath(ckpt)
            spec = {"kind": "checkpoint", "path": checkpoint, "device": device, "use_ema": use_ema,
                    "config_overrides": dict(config_overrides or {}),
                    "normalizer": norm.state_dict() if norm is not None else None}
        elif isinstance(policy, Policy):
            pol, norm = policy, _as_normalizer(normalizer)
            restore_training = pol.training
            pol.eval()
            spec = {"kind": "module", "name": pol.name, "config": pol.config.to_dict(),
                    "state_dict": {k: v.detach().cpu() for k, v in pol.state_dict().items()},
                    "normalizer": norm.state_dict() if norm is not None else None}
        else:
            raise TypeError(f"policy must be a Policy, a checkpoint path or 'expert', got {type(policy).__name__}")
        spec["embodiment"] = embodiment
        actor = _PolicyActor(pol, norm, embodiment)
        policy_config = pol.config.to_dict()

    rc = _RunConfig(task=task, embodiment=embodiment, randomize=axes, max_steps=max_steps,
                    image_size=int(image_size), seed=int(seed))
    tspec = get_task(task)
    subs = tspec.subtasks
    from tqdm.auto import tqdm

    bar = tqdm(total=episodes, desc=f"eval {actor.name} {task}", unit="ep", disable=not progress,
               dynamic_ncols=True)
    records: list[EpisodeRecord] = []

    def done(rec: EpisodeRecord) -> None:
        records.append(rec)
        bar.update(1)
        bar.set_postfix(SR=f"{sum(r.success for r in records) / len(records):.2f}")

    hooks = None
    try:
        if workers == 1:
            if live is not None or rerun_save is not None:
                from wamlab.sim.world import CONTROL_DT

                hooks = _LiveHooks(live, rerun_save, vis, log_fn, fps=1.0 / CONTROL_DT)
            for i in range(episodes):
                done(_run_episode(actor, rc, i, hooks))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(min(workers, episodes), mp_context=mp.get_context("spawn"),
                                     initializer=_worker_init, initargs=(spec,)) as pool:
                futures = [pool.submit(_worker_episode, rc, i) for i in range(episodes)]
                try:
                    for fut in as_completed(futures):
                        done(fut.result())
                except BaseException:
                    for fut in futures:
                        fut.cancel()
                    raise
    finally:
        bar.close()
        if hooks is not None:
            hooks.close()
        if restore_training:
            policy.train()
    records.sort(key=lambda r: r.index)
    return EvalResult(
        policy=actor.name, task=task, episodes=records, subtask_kinds=[s.kind for s in subs],
        subtask_names=[s.instruction for s in subs], seed=int(seed), embodiment=embodiment,
        randomize=list(axes), max_steps=max_steps, image_size=int(image_size),
        action_mode=actor.env_kwargs()["action_mode"], workers=workers, num_parameters=actor.num_parameters,
        checkpoint=checkpoint, policy_config=policy_config, wall_s=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------------
# command line (``wamlab eval``)


def eval_cli(ckpt: str, task: str, *, episodes: int, workers: int = 1, seed: int = 0, live: str | None = None,
             out: str | os.PathLike | None = None, embodiment: str = "robot", randomize: str | None = None,
             max_steps: int | None = None, image_size: int | None = None, rerun_save: str | None = None,
             device: str | None = None, progress: bool = True, normalizer: Any = None) -> EvalResult:
    """What ``wamlab eval CKPT --task T --episodes N`` does: evaluate, print, save JSON.

    ``device`` is checked first (:func:`wamlab.bounds.check_device`); ``workers`` is capped
    at the CPU cores (with a note); ``image_size`` None takes the size of the checkpoint's
    training images (recorded by ``wamlab train``; 64 for the expert and older checkpoints),
    and another size is refused. The ``out`` file is locked for the run
    (:class:`wamlab.lock.OutputLock`): a second eval writing it at the same time is refused.
    """
    from wamlab.bounds import check_device, cpu_cores

    check_device(device)
    if isinstance(workers, int) and not isinstance(workers, bool) and workers > cpu_cores():
        print(f"wamlab eval: --workers {workers} lowered to {cpu_cores()} (the CPU cores)", file=sys.stderr)
        workers = cpu_cores()
    if ckpt != EXPERT:
        image_size = _checked_image_size(ckpt, image_size)
    image_size = 64 if image_size is None else image_size
    if out is None:
        return _eval_cli(ckpt, task, episodes, workers, seed, live, None, embodiment, randomize, max_steps,
                         image_size, rerun_save, device, progress, normalizer)
    from wamlab.bounds import path_errors
    from wamlab.lock import OutputLock

    with path_errors("--out"), OutputLock(out, what="wamlab eval", is_file=True):
        return _eval_cli(ckpt, task, episodes, workers, seed, live, out, embodiment, randomize, max_steps,
                         image_size, rerun_save, device, progress, normalizer)


def _checked_image_size(ckpt: str | os.PathLike, image_size: int | None) -> int | None:
    """The image size to render for ``ckpt``: its training images' (``extra.json`` "data"
    "image_hw", written by ``wamlab train``) when ``image_size`` is None; a ConfigError when
    ``image_size`` differs from it. Unknown (older checkpoints): ``image_size`` as given."""
    from wamlab.io import load_json

    try:
        extra = load_json(_checkpoint_dir(ckpt) / "extra.json")
    except CheckpointError:
        return image_size
    data = extra.get("data") if isinstance(extra, Mapping) else None
    hw = data.get("image_hw") if isinstance(data, Mapping) else None
    if not isinstance(hw, Mapping) or not hw:
        return image_size
    sizes = {(int(v[0]), int(v[1])) for v in hw.values() if isinstance(v, list | tuple) and len(v) == 2}
    if len(sizes) != 1:
        return image_size
    h, w = sizes.pop()
    if h != w:  # not square: rendering cannot match it anyway
        return image_size
    if image_size is None:
        return h
    if int(image_size) != h:
        raise ConfigError(f"--image-size {image_size}: {ckpt} was trained on {h}x{w} images "
                          f"({data.get('root', 'its dataset')}); evaluate with --image-size {h}")
    return int(image_size)


def _eval_cli(ckpt, task, episodes, workers, seed, live, out, embodiment, randomize, max_steps, image_size,
              rerun_save, device, progress, normalizer) -> EvalResult:
    axes = None
    if randomize is not None:
        axes = () if randomize.strip().lower() in ("", "none") else tuple(
            a.strip() for a in randomize.split(",") if a.strip())
    policy = EXPERT if ckpt == EXPERT else ckpt
    res = evaluate(policy, task, episodes=episodes, seed=seed, workers=workers, embodiment=embodiment,
                   randomize=axes, max_steps=max_steps, live=live, rerun_save=rerun_save, progress=progress,
                   image_size=image_size, device=device, normalizer=normalizer)
    print(res.summary())
    print(format_table(res))
    if out is not None:
        path = res.save(out)
        print(f"wamlab eval: results -> {path}")
    return res

