"""Cached-prior runtime of Being-M0.7 (§3.4 "Inference", App. A.5).

The prior world-action model runs at a low rate and the action expert at the chunk
rate:

* every ``refresh_every`` control steps (paper: 3.5 s) :meth:`BeingRuntime.refresh`
  encodes the K context frames with the frozen encoder, builds the window's context
  motion from the robot's recorded kinematics and runs the prior's N = 10 Euler steps
  (:meth:`BeingPolicy.prior_rollout`), keeping per step n the expert-side K/V of the
  connected prior layers (``H_n``) and the step's clean-motion plan;
* every chunk (``n_action_steps``; paper: 0.4 s) :meth:`BeingRuntime.query` encodes only
  the current frame and runs the expert's N steps over the cache with the latest
  observation ``O_cur`` (image latent, proprioception, progress);
* **motion-level feedback path**: the runtime records the robot's unified motion at every
  control step (``observation.motion``, the 22-D head-root representation of the same
  function the human data uses), so at a query between refreshes the robot's current
  kinematics, expressed in the cached window's canonical frame, and their deviation from
  the cached plan at that time enter the expert as one observation token. The expert thus
  sees body and end-effector deviations without waiting for the next refresh and without
  relying on vision alone.

``use_cache=False`` recomputes the prior at every query (the reference the benchmark
compares against). The runtime serves batch size 1 (one closed-loop episode).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.bench import timeit
from wamlab.models.being import data as bd

__all__ = ["BeingRuntime"]


class BeingRuntime:
    """Refresh / query scheduling, motion history and timings of one policy.

    Attributes after a run: ``refresh_ms`` / ``query_ms`` (wall times of every refresh and
    every expert query), ``cache`` (the current :class:`~.model.PriorCache`),
    ``cache_step`` (control step of its context's last frame), ``step``.
    """

    def __init__(self, policy) -> None:
        self._policy = [policy]  # a list, so the runtime is not registered as a submodule
        self.reset()

    @property
    def policy(self):
        return self._policy[0]

    def reset(self) -> None:
        self.motion_frames: list[np.ndarray] = []
        self.step = -1
        self.cache = None
        self.cache_step: int | None = None
        self.context_keypoints = None
        self.refresh_ms: list[float] = []
        self.query_ms: list[float] = []
        self.refresh_steps: list[int] = []

    # -- history
    def observe(self, obs: Mapping[str, Any]) -> None:
        """Record the newest frame's unified motion (call once per control step)."""
        m = obs[keys.OBS_MOTION]
        m = m[:, -1] if m.ndim == 3 else m
        if m.shape[0] != 1:
            raise ValueError(f"being runtime: closed-loop batch size must be 1, got {m.shape[0]}")
        self.motion_frames.append(m[0].detach().cpu().numpy().astype(np.float64))
        self.step += 1

    def _ensure_history(self, obs: Mapping[str, Any]) -> None:
        if not self.motion_frames:  # predict_action_chunk called without select_action
            self.observe(obs)

    def _keypoints(self):
        return bd.episode_keypoints(np.stack(self.motion_frames))

    # -- the two rates
    def needs_refresh(self) -> bool:
        c = self.policy.config
        return (self.cache is None or not c.use_cache
                or self.step - int(self.cache_step) >= c.refresh_every)

    @torch.inference_mode()
    def refresh(self, obs: Mapping[str, Any], *, generator: torch.Generator | None = None) -> None:
        """Run the prior on the current context and keep its per-step caches."""
        t0 = time.perf_counter()
        pol, c = self.policy, self.policy.config
        self._ensure_history(obs)
        t, K, d = self.step, c.context, c.decimation
        images = obs[keys.image_key("head")]
        if images.ndim == 4:
            images = images.unsqueeze(1)
        if images.shape[1] < K:
            images = torch.cat([images[:, :1].expand(-1, K - images.shape[1], -1, -1, -1), images], 1)
        images = images[:, -K:]
        z = bd.encode_frames(pol.visual_encoder(), images[0], c.visual_pool).unsqueeze(0)
        idx = np.clip(t - d * np.arange(K - 1, -1, -1), 0, None)
        kp = bd.select_keypoints(self._keypoints(), idx)
        m_ctx = torch.from_numpy(bd.window_motion(kp)).unsqueeze(0)
        self.cache = pol.prior_rollout(z, m_ctx, obs[keys.TASK], generator=generator)
        self.cache_step = t
        self.context_keypoints = kp
        self.refresh_steps.append(t)
        self.refresh_ms.append(1e3 * (time.perf_counter() - t0))

    @torch.inference_mode()
    def query(self, obs: Mapping[str, Any], *, generator: torch.Generator | None = None) -> torch.Tensor:
        """One action chunk ``[1, H, A]`` (refreshing the prior first when due)."""
        pol, c = self.policy, self.policy.config
        self._ensure_history(obs)
        if self.needs_refresh():
            self.refresh(obs, generator=generator)
        t0 = time.perf_counter()
        images = obs[keys.image_key("head")]
        current = images[:, -1] if images.ndim == 5 else images
        latent = bd.encode_frames(pol.visual_encoder(), current, c.query_grid)
        state = obs[keys.OBS_STATE]
        state = (state[:, -1] if state.ndim == 3 else state).float()
        progress = torch.tensor([min(1.0, self.step / c.progress_horizon)])
        feedback = None
        if c.motion_feedback:
            kp_now = bd.select_keypoints(self._keypoints(), [self.step])
            feedback = torch.from_numpy(bd.feedback_obs(self.context_keypoints, kp_now)).unsqueeze(0)
        offset = torch.tensor([float(self.step - self.cache_step)])
        chunk = pol.expert_rollout(self.cache, latent, state, progress, feedback, offset, generator=generator)
        self.query_ms.append(1e3 * (time.perf_counter() - t0))
        return chunk


def bench_observation(config, seed: int = 0) -> dict[str, Any]:
    """A synthetic batch-1 observation (random frames and state, a standing body)."""
    g = torch.Generator().manual_seed(seed)
    K, s = config.context, config.image_size
    motion = torch.zeros(1, K, 22)
    motion[..., 2] = 1.2  # head height (m)
    motion[..., 4] = 1.0  # identity 6D tilt
    motion[..., 8] = 1.0
    return {keys.image_key("head"): torch.rand(1, K, 3, s, s, generator=g),
            keys.OBS_STATE: torch.randn(1, K, config.state_dim, generator=g),
            keys.OBS_MOTION: motion, keys.TASK: ["Walk to the table and pick up the apple."]}


def measure_latency(policy, reps: int = 20, obs: Mapping[str, Any] | None = None) -> dict[str, float]:
    """Wall time (ms) of one expert query with the cached prior vs recomputing the prior.

    Same process, same observation: ``cached_query_ms`` is :meth:`BeingRuntime.query`
    while the cache is fresh (current-frame encoding + N expert steps);
    ``recompute_query_ms`` is a refresh (K-frame encoding + N prior steps) followed by
    the same query; ``prior_refresh_ms`` the refresh alone; ``speedup_x`` their ratio.
    """
    policy.eval()
    c = policy.config
    obs = obs if obs is not None else bench_observation(c)
    rt = policy.runtime
    rt.reset()
    for _ in range(c.context * c.decimation):
        rt.observe(obs)
    rt.refresh(obs)

    def cached() -> None:
        rt.query(obs)  # the cache is fresh: no refresh
        rt.step = int(rt.cache_step)  # stay inside the refresh window

    def recompute() -> None:
        rt.refresh(obs)
        rt.query(obs)

    t_c = timeit(cached, repeats=reps)
    t_r = timeit(recompute, repeats=max(3, reps // 4))
    t_p = timeit(lambda: rt.refresh(obs), repeats=max(3, reps // 4))
    rt.reset()
    out = {"cached_query_ms": 1e3 * t_c["mean_s"], "cached_query_min_ms": 1e3 * t_c["min_s"],
           "recompute_query_ms": 1e3 * t_r["mean_s"], "recompute_query_min_ms": 1e3 * t_r["min_s"],
           "prior_refresh_ms": 1e3 * t_p["mean_s"]}
    out["speedup_x"] = out["recompute_query_ms"] / out["cached_query_ms"]
    return out
