"""Being-M0.7 training windows: frozen visual latents, window-canonical motion, query times.

The prior sees a window of ``T = K + F`` frames at its own rate (one frame every
``d = decimation`` control steps): frames ``r - d (K - 1), ..., r`` are the clean context
and ``r + d, ..., r + d F`` the future it generates (§3.1: C = {1..K}, Q = {K+1..T}).
The action expert is queried at ``q = r + k`` with ``k`` one of the offsets at which the
runtime queries it between two prior refreshes (``0, n_action_steps, ...`` below
``refresh_every``), and learns the chunk ``a_q .. a_{q+H-1}`` (§3.4 "select an action
query time q within the prediction interval").

* **Visual latents** (§3.2 "Latent Visual Representation", Z = E(V)): every head frame
  goes once through the frozen encoder (:func:`encode_frames`): the CLS token plus the
  patch grid average-pooled to ``pool x pool`` tokens, ``[T, P, D]``.
* **Motion** (§3.2, ``wamlab.sim.motion``): the dataset stores the 22-D motion at the
  control rate, canonical at the episode's first frame. Its per-frame velocities are per
  control step, so a window at 5 Hz cannot just subsample them: each episode is decoded
  once to keypoints (:func:`episode_keypoints`) and every window's frames are encoded
  again (:func:`window_motion`), canonical at the window's first frame ("each sequence
  is canonicalized"). Raw units (m, rad); the model standardises internally.
* **Motion feedback** (§3.4): :func:`feedback_obs` is the robot's observed kinematics at
  ``q`` in the window's canonical frame: the frame-local dims (height, 6D tilt, local
  hands and feet; 19) and the decoded head position g (3).

Sample keys (beside ``observation.state``, ``action``, ``action_is_pad``, ``task`` and
the ``mask.*`` modality masks of :mod:`wamlab.keys`): :data:`WINDOW_LATENTS` ``[T, P, D]``,
:data:`WINDOW_MOTION` ``[T, 22]``, :data:`WINDOW_PAD` ``[T]`` (future frames past the
episode end), :data:`QUERY_LATENT` ``[Pq, D]`` (the query frame's tokens pooled to the
expert's grid, ``query_pool``), :data:`QUERY_OFFSET` (``k``, float),
:data:`PROGRESS` (``q / progress_horizon``), :data:`FEEDBACK` ``[22]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from wamlab import keys
from wamlab.sim.embodiment import Keypoints
from wamlab.sim.motion import MotionSpec, decode_head_position, decode_motion, encode_motion

__all__ = [
    "FEEDBACK",
    "FEEDBACK_DIM",
    "LOCAL_DIMS",
    "PROGRESS",
    "QUERY_LATENT",
    "QUERY_OFFSET",
    "WINDOW_LATENTS",
    "WINDOW_MOTION",
    "WINDOW_PAD",
    "BeingWindows",
    "Episode",
    "encode_frames",
    "episode_keypoints",
    "feedback_obs",
    "pool_tokens",
    "select_keypoints",
    "window_motion",
]

WINDOW_LATENTS = "being.window_latents"
WINDOW_MOTION = "being.window_motion"
WINDOW_PAD = "being.window_is_pad"
QUERY_LATENT = "being.query_latent"
QUERY_OFFSET = "being.query_offset"
PROGRESS = "being.progress"
FEEDBACK = "being.feedback"

# frame-local dims of a motion frame: height, 6D tilt, local hands and feet (not the
# velocities, which refer to the previous frame)
LOCAL_DIMS = (2, *range(4, 22))
FEEDBACK_DIM = len(LOCAL_DIMS) + 3


# ----------------------------------------------------------------------------- features


@torch.no_grad()
def encode_frames(encoder: torch.nn.Module, images: np.ndarray | Tensor, pool: int,
                  batch: int = 128) -> Tensor:
    """Frozen visual latents ``[N, 1 + pool**2, D]`` of RGB frames.

    ``images``: uint8 ``[N, H, W, 3]`` (dataset layout) or a float/uint8 tensor
    ``[N, 3, H, W]``. The encoder returns ``[N, 1 + g*g, D]`` (CLS first, row-major
    patches); the ``g x g`` grid is average-pooled to ``pool x pool``.
    """
    if isinstance(images, np.ndarray):
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [N, H, W, 3], got {images.shape}")
        x = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2)))
    else:
        x = images
    try:
        device = next(encoder.parameters()).device
    except StopIteration:
        device = torch.device("cpu")
    out = [pool_tokens(encoder(x[i:i + batch].to(device)), pool) for i in range(0, x.shape[0], batch)]
    return torch.cat(out) if out else torch.zeros(0, 1 + pool * pool, 0)


def pool_tokens(tokens: Tensor, pool: int) -> Tensor:
    """Encoder tokens ``[N, 1 + g*g, D]`` (CLS first, row-major patches) -> float32
    ``[N, 1 + pool**2, D]``: the CLS token, then the ``g x g`` patch grid average-pooled to
    ``pool x pool``."""
    cls, patches = tokens[:, :1], tokens[:, 1:]
    g = int(round(patches.shape[1] ** 0.5))
    if g * g != patches.shape[1]:
        raise ValueError(f"encoder returned {patches.shape[1]} patch tokens, not a square grid")
    grid = patches.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[-1], g, g)
    pooled = F.adaptive_avg_pool2d(grid, pool).flatten(2).transpose(1, 2)
    return torch.cat([cls, pooled], dim=1).float()


def episode_keypoints(motion: np.ndarray) -> Keypoints:
    """World-free keypoints ``[T, ...]`` of an episode's control-rate motion ``[T, 22]``."""
    return decode_motion(np.asarray(motion, np.float64))


def select_keypoints(kp: Keypoints, idx: Sequence[int] | np.ndarray) -> Keypoints:
    idx = np.asarray(idx, dtype=np.int64)
    return Keypoints(head_pos=kp.head_pos[idx], head_rot=kp.head_rot[idx], hands=kp.hands[idx],
                     feet=kp.feet[idx])


def window_motion(kp: Keypoints) -> np.ndarray:
    """The 22-D motion ``[T, 22]`` of a window's keypoints, canonical at its first frame."""
    return encode_motion(kp).astype(np.float32)


def feedback_obs(kp_context: Keypoints, kp_query: Keypoints) -> np.ndarray:
    """Observed kinematics at the query time, in the window's canonical frame: ``[22]``.

    ``kp_context``: the window's K context frames (``[K, ...]``; its first frame fixes the
    canonical frame); ``kp_query``: one frame (``[1, ...]``). Returns the query frame's
    frame-local motion dims (:data:`LOCAL_DIMS`) followed by its decoded head position.
    """
    seq = Keypoints(*(np.concatenate([a, b]) for a, b in zip(
        (kp_context.head_pos, kp_context.head_rot, kp_context.hands, kp_context.feet),
        (kp_query.head_pos, kp_query.head_rot, kp_query.hands, kp_query.feet))))
    m = encode_motion(seq)
    g = decode_head_position(m)[-1]
    return np.concatenate([m[-1, list(LOCAL_DIMS)], g]).astype(np.float32)


# ----------------------------------------------------------------------------- episodes


@dataclass
class Episode:
    """One episode's arrays for the windows (``None``: that modality is not available)."""

    latents: np.ndarray | None  # [T, P, D] float32
    keypoints: Keypoints | None  # [T, ...]
    state: np.ndarray | None  # [T, S]
    action: np.ndarray | None  # [T, A]
    task: str
    length: int
    source: str = ""
    tokens: np.ndarray | None = None  # [T, 1 + g*g, D]: the encoder's unpooled tokens (a memmap view)

    def without(self, *, video: bool = False, motion: bool = False) -> Episode:
        """A copy with the video and/or motion stream removed (video-only / motion-only data)."""
        return Episode(None if video else self.latents, None if motion else self.keypoints,
                       self.state, self.action, self.task, self.length, self.source,
                       None if video else self.tokens)


class BeingWindows(Dataset):
    """Windows for pretraining (any episode) or post-training (episodes with actions).

    Args:
        episodes: :class:`Episode` list.
        context, future, decimation: K, F, d of the prior window.
        horizon: action chunk H; ``with_query`` adds the expert's query samples.
        query_offsets: offsets ``k`` (control steps after the last context frame)
            at which the expert is queried; each window start ``r`` yields one sample per
            offset for episodes with actions (one sample, ``k = 0``, otherwise).
        progress_horizon: control steps that map to execution progress 1.
        latent_shape, state_dim, action_dim: zero-filled shapes of missing streams.
        stride: use every ``stride``-th window start ``r``.
        query_pool: the query frame's latent is the episode's ``tokens`` at that frame
            pooled to this grid (:func:`pool_tokens`; the policy's ``query_grid``); None:
            its ``latents`` at that frame (the prior's pooling).
    """

    def __init__(self, episodes: Sequence[Episode], *, context: int, future: int, decimation: int,
                 horizon: int, query_offsets: Sequence[int] = (0,), progress_horizon: int = 300,
                 latent_shape: tuple[int, int], state_dim: int, action_dim: int, stride: int = 1,
                 query_pool: int | None = None):
        self.episodes = list(episodes)
        self.query_pool = None if query_pool is None else int(query_pool)
        for e, ep in enumerate(self.episodes):
            if self.query_pool is not None and ep.latents is not None and ep.tokens is None:
                raise ValueError(f"BeingWindows: episode {e} ({ep.source or 'no source'}) has no encoder tokens; "
                                 f"query_pool={self.query_pool} pools the query frame from them")
        self.K, self.F, self.d, self.H = int(context), int(future), int(decimation), int(horizon)
        self.offsets = tuple(int(k) for k in query_offsets)
        self.progress_horizon = int(progress_horizon)
        self.latent_shape = tuple(latent_shape)
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        index = []
        for e, ep in enumerate(self.episodes):
            offs = self.offsets if ep.action is not None else (0,)
            for r in range(0, ep.length, max(1, int(stride))):
                for k in offs:
                    index.append((e, r, k))
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, Any]:
        e, r, k = (int(v) for v in self.index[i])
        ep = self.episodes[e]
        T = ep.length
        K, Fu, d = self.K, self.F, self.d
        rel = np.arange(K + Fu) - (K - 1)
        raw = r + d * rel
        idx = np.clip(raw, 0, T - 1)
        pad = raw > T - 1
        q = min(r + k, T - 1)
        P, D = self.latent_shape
        out: dict[str, Any] = {}
        if ep.latents is not None:
            out[WINDOW_LATENTS] = torch.from_numpy(ep.latents[idx])
            out[QUERY_LATENT] = self._query_latent(ep, q)
        else:
            out[WINDOW_LATENTS] = torch.zeros(K + Fu, P, D)
            Pq = P if self.query_pool is None else 1 + self.query_pool ** 2
            out[QUERY_LATENT] = torch.zeros(Pq, D)
        if ep.keypoints is not None:
            kp = select_keypoints(ep.keypoints, idx)
            out[WINDOW_MOTION] = torch.from_numpy(window_motion(kp))
            out[FEEDBACK] = torch.from_numpy(feedback_obs(select_keypoints(kp, range(K)),
                                                          select_keypoints(ep.keypoints, [q])))
        else:
            out[WINDOW_MOTION] = torch.zeros(K + Fu, MotionSpec.DIM)
            out[FEEDBACK] = torch.zeros(FEEDBACK_DIM)
        out[WINDOW_PAD] = torch.from_numpy(pad)
        out[QUERY_OFFSET] = torch.tensor(float(q - r))
        out[PROGRESS] = torch.tensor(min(1.0, q / self.progress_horizon))
        if ep.state is not None:
            out[keys.OBS_STATE] = torch.from_numpy(ep.state[q].astype(np.float32))
        else:
            out[keys.OBS_STATE] = torch.zeros(self.state_dim)
        if ep.action is not None:
            a_idx = np.arange(q, q + self.H)
            out[keys.ACTION] = torch.from_numpy(ep.action[np.clip(a_idx, 0, T - 1)].astype(np.float32))
            out[keys.pad_key(keys.ACTION)] = torch.from_numpy(a_idx > T - 1)
        else:
            out[keys.ACTION] = torch.zeros(self.H, self.action_dim)
            out[keys.pad_key(keys.ACTION)] = torch.ones(self.H, dtype=torch.bool)
        out[keys.MASK_VIDEO] = torch.tensor(ep.latents is not None)
        out[keys.MASK_MOTION] = torch.tensor(ep.keypoints is not None)
        out[keys.MASK_ACTION] = torch.tensor(ep.action is not None)
        out[keys.TASK] = ep.task
        return out

    def _query_latent(self, ep: Episode, q: int) -> Tensor:
        if self.query_pool is None:
            return torch.from_numpy(ep.latents[q])
        return pool_tokens(torch.from_numpy(np.array(ep.tokens[q:q + 1])), self.query_pool)[0]
