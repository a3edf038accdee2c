"""Actors of closed-loop evaluation: what picks the action in the episode loop
(:func:`wamlab.sim.rollout.rollout`) behind a :class:`~wamlab.sim.env.WamEnv`.

:class:`PolicyActor` runs a policy through its :class:`~wamlab.processor.ObservationAdapter`
and times ``select_action``; :class:`ExpertActor` lets the task's scripted expert drive the
env as its autopilot and times ``Expert.act`` (or ``act_human``). Both set ``last_ms``, the
latency of their last call, and say which env they need (:meth:`env_kwargs`).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.data.recording import _env_state
from wamlab.errors import ConfigError
from wamlab.processor import ObservationAdapter

__all__ = ["ACTION_MODES", "EXPERT", "ExpertActor", "PolicyActor"]

EXPERT = "expert"
ACTION_MODES = {16: "joint", 17: "ee"}  # action_dim -> WamEnv action mode


class ExpertActor:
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


class PolicyActor:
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
        if dim not in ACTION_MODES:
            raise ConfigError(f"policy {policy.name!r} has action_dim {dim}; the robot's actions are 16 "
                             f"('joint' mode) or 17 ('ee' mode)")
        self.action_mode = ACTION_MODES[dim]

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
