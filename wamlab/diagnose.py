"""Why a trained policy fails closed loop: its error along expert trajectories, and a trace.

Two measurements a researcher takes when a policy with a low held-out loss scores 0:

* :func:`expert_replay_error` -- **open-loop error on the expert's states**. Each episode
  is driven by the task's scripted expert (the env's autopilot, exactly as ``wamlab
  collect`` records it) while the policy is queried through the evaluation path at every
  control step, as in a rollout (``PolicyActor``: the checkpoint's normalizer and
  observation adapter, chunk execution and ensembling of its config). Its actions are
  discarded. Per action dimension the report gives ``mean |a_policy - a_expert| /
  std(a_expert)`` over every step, beside the same for a constant prediction of the
  expert's mean action (the "predict the average" baseline). Dimensions the expert never
  moves (std 0) have no normalised error: they are listed in ``constant_dims`` and their
  raw error is in ``raw_l1``. A policy near its baseline on a dimension has not learned it;
  one that is accurate here and still fails closed loop fails from its own states
  (compounding error, covariate shift), which :func:`rollout_trace` shows.
* :func:`rollout_trace` -- **a closed-loop trace**: per control step the palm positions,
  the base pose, the task's objects and the subtask index, from the policy's own
  rollout (or the expert's, ``autopilot=True``, for comparison).
* :func:`input_excursions` -- **what the policy reads, normalised**: per control step the
  largest ``|value|`` of every normalised observation key and its dimension. Quantile-
  normalised demonstrations lie in [-1, 1]; a policy whose own states read far outside
  (a near-constant feature divided by its tiny range) is fed inputs it never trained on,
  and its actions stop depending on what it sees.

Both use the seeds given (pass held-out seeds, see :mod:`wamlab.seeds`) and the caller's
torch thread count.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from wamlab.actors import PolicyActor
from wamlab.data.normalize import Normalizer
from wamlab.errors import ConfigError
from wamlab.evaluate import _make_env, _RunConfig, _task_axes, load_for_eval
from wamlab.sim.robot import G1Robot
from wamlab.sim.rollout import RolloutHooks, rollout
from wamlab.sim.scene import door_angle

__all__ = ["ReplayError", "expert_replay_error", "input_excursions", "normalised_errors", "rollout_trace"]

SETTLE_STEPS = 5  # as evaluate's episodes


class _ReplayActor(PolicyActor):
    """The evaluation actor, with the task's expert driving the env (autopilot)."""

    autopilot = True


class _TracedActor(PolicyActor):
    autopilot = False


class _ActionPairs(RolloutHooks):
    """``(policy action, applied expert action)`` of every control step."""

    def __init__(self) -> None:
        self.policy: list[np.ndarray] = []
        self.expert: list[np.ndarray] = []

    def on_step(self, env, obs, info, action) -> None:
        self.policy.append(np.asarray(action, np.float64))
        self.expert.append(np.asarray(info["action"], np.float64))


@dataclass
class ReplayError:
    """What :func:`expert_replay_error` measured (action dims in the env's layout).

    ``policy_l1[d]`` / ``baseline_l1[d]``: mean absolute error over every step divided by
    the expert's std on dim ``d`` (NaN on ``constant_dims``); ``raw_l1[d]``: the policy's
    mean absolute error in action units; ``steps``: control steps measured."""

    policy: str
    task: str
    seeds: list[int]
    steps: int
    policy_l1: list[float]
    baseline_l1: list[float]
    raw_l1: list[float]
    constant_dims: list[int]
    dim_names: list[str] = field(default_factory=list)

    def mean(self, dims: Sequence[int] | None = None) -> tuple[float, float]:
        """``(policy, baseline)`` normalised error averaged over ``dims`` (default: every
        non-constant dimension)."""
        use = [d for d in (range(len(self.policy_l1)) if dims is None else dims) if d not in self.constant_dims]
        if not use:
            raise ValueError("ReplayError.mean: no non-constant dimension among those asked")
        return (float(np.mean([self.policy_l1[d] for d in use])), float(np.mean([self.baseline_l1[d] for d in use])))

    def to_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else float(x)

        return {"policy": self.policy, "task": self.task, "seeds": list(self.seeds), "steps": self.steps,
                "policy_l1": [num(x) for x in self.policy_l1], "baseline_l1": [num(x) for x in self.baseline_l1],
                "raw_l1": [float(x) for x in self.raw_l1], "constant_dims": list(self.constant_dims),
                "dim_names": list(self.dim_names), "mean": dict(zip(("policy", "baseline"), self.mean()))}


def normalised_errors(policy_actions: np.ndarray, expert_actions: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """``(policy_l1, baseline_l1, raw_l1, constant_dims)`` of ``[N, A]`` action pairs (see
    :class:`ReplayError`)."""
    a, e = np.asarray(policy_actions, np.float64), np.asarray(expert_actions, np.float64)
    if a.shape != e.shape or a.ndim != 2 or len(a) == 0:
        raise ValueError(f"normalised_errors: need two [N, A] arrays of one shape, got {a.shape} and {e.shape}")
    std = e.std(axis=0)
    constant = [int(d) for d in np.flatnonzero(std <= 1e-9)]
    safe = np.where(std > 1e-9, std, np.nan)
    raw = np.abs(a - e).mean(axis=0)
    return raw / safe, np.abs(e.mean(axis=0) - e).mean(axis=0) / safe, raw, constant


def _dim_names(mode: str, dim: int) -> list[str]:
    names = [""] * dim
    for part, sl in G1Robot.action_layout(mode).items():
        for j, d in enumerate(range(*sl.indices(dim))):
            names[d] = f"{part}[{j}]"
    return names


def _load(run: str | os.PathLike, device: str, config_overrides: Mapping[str, Any] | None = None):
    return load_for_eval(run, device=device, config_overrides=config_overrides)


def expert_replay_error(run: str | os.PathLike, task: str, seeds: Sequence[int], *, max_steps: int | None = None,
                        image_size: int = 64, device: str = "cpu") -> ReplayError:
    """The policy of ``run`` queried along the expert's episodes of ``task`` at ``seeds``
    (see the module docstring). ``max_steps`` caps each episode (None: the expert's end)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ConfigError("expert_replay_error: seeds is empty")
    policy, normalizer, _ = _load(run, device)
    pairs = _ActionPairs()
    actor = None
    for seed in seeds:
        actor = _ReplayActor(policy, normalizer)
        rc = _RunConfig(task=task, embodiment="robot", randomize=_task_axes(task, None), max_steps=max_steps,
                        image_size=int(image_size), seed=seed)
        env = _make_env(actor, rc)
        try:
            obs, info = env.reset(seed=seed)
            actor.reset(env, obs, info)
            res = rollout(env, actor, [pairs], obs=obs, info=info, settle_steps=SETTLE_STEPS)
            if res.error is not None:
                raise RuntimeError(f"expert_replay_error: {task} seed {seed}: {res.error}")
        finally:
            env.close()
    pol, base, raw, constant = normalised_errors(np.stack(pairs.policy), np.stack(pairs.expert))
    return ReplayError(policy=policy.name, task=task, seeds=seeds, steps=len(pairs.policy),
                       policy_l1=pol.tolist(), baseline_l1=base.tolist(), raw_l1=raw.tolist(),
                       constant_dims=constant, dim_names=_dim_names(actor.action_mode, pol.shape[0]))


class _Trace(RolloutHooks):
    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self._has_door: bool | None = None

    def _door_deg(self, world) -> float | None:
        """The cabinet door's hinge angle (degrees, 0 closed), None in a scene without one."""
        if self._has_door is False:
            return None
        try:
            angle = float(np.degrees(door_angle(world.model, world.data)))
        except KeyError:  # queries._id: the scene has no cabinet hinge
            self._has_door = False
            return None
        self._has_door = True
        return angle

    def on_step(self, env, obs, info, action) -> None:
        p = env.world.privileged()
        self.rows.append({"step": len(self.rows), "ee_pos": p["ee_pos"].tolist(), "base_pose": p["base_pose"].tolist(),
                          "objects": {n: np.asarray(pose)[:3].tolist() for n, pose in p["objects"].items()},
                          "door_deg": self._door_deg(env.world), "subtask_index": int(p["subtask_index"]),
                          "action": None if action is None else np.asarray(action, float).tolist()})


def rollout_trace(run: str | os.PathLike, task: str, seed: int, *, max_steps: int, autopilot: bool = False,
                  image_size: int = 64, device: str = "cpu",
                  config_overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """One episode of ``task`` at ``seed``: ``{"success", "steps", "error", "rows": [{step,
    ee_pos [[left xyz], [right xyz]], base_pose [x, y, yaw], objects {name: xyz},
    subtask_index, action}]}``, driven by the policy of ``run`` (or by the expert,
    ``autopilot``). ``config_overrides`` change the loaded policy's config for the rollout
    (how its chunks are executed: ``n_action_steps``, ``temporal_ensemble_m``), as
    :func:`wamlab.evaluate.evaluate`'s do."""
    policy, normalizer, _ = _load(run, device, config_overrides)
    actor = (_ReplayActor if autopilot else _TracedActor)(policy, normalizer)
    trace = _Trace()
    success, res = _episode(actor, trace, task, seed, max_steps, image_size)
    return {"policy": policy.name, "task": task, "seed": int(seed), "autopilot": bool(autopilot),
            "success": success, "steps": int(res.steps), "error": res.error, "rows": trace.rows}


def _episode(actor, hook: RolloutHooks, task: str, seed: int, max_steps: int, image_size: int):
    """One episode of ``task`` at ``seed`` driven by ``actor`` with ``hook``: ``(success, RolloutResult)``."""
    rc = _RunConfig(task=task, embodiment="robot", randomize=_task_axes(task, None), max_steps=int(max_steps),
                    image_size=int(image_size), seed=int(seed))
    env = _make_env(actor, rc)
    try:
        obs, info = env.reset(seed=int(seed))
        actor.reset(env, obs, info)
        res = rollout(env, actor, [hook], obs=obs, info=info, settle_steps=SETTLE_STEPS)
        return bool(env.world.success()) and res.error is None, res
    finally:
        env.close()


class _RecordingNormalizer:
    """A normalizer that keeps, per call of :meth:`normalize`, the largest ``|value|`` of each
    normalised key over its newest frame, and that value's dimension."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.rows: list[dict[str, Any]] = []

    def normalize(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        out = self.inner.normalize(batch)
        row = {}
        for key, mode in self.inner.modes.items():
            value = out.get(key)
            if mode == "identity" or value is None or not hasattr(value, "detach"):
                continue
            newest = value.detach().float().reshape(-1, value.shape[-1])[-1].abs()
            dim = int(newest.argmax())
            row[key] = {"max_abs": float(newest[dim]), "dim": dim}
        self.rows.append(row)
        return out

    def unnormalize(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        return self.inner.unnormalize(batch)


def input_excursions(run: str | os.PathLike, task: str, seed: int, *, max_steps: int, autopilot: bool = False,
                     image_size: int = 64, device: str = "cpu", hold_constant: bool | None = None,
                     threshold: float = 3.0) -> dict[str, Any]:
    """One episode of ``task`` at ``seed`` (the policy's own, or the expert's with
    ``autopilot``) with the policy's normalised inputs recorded at every step it reads them.

    Returns ``{"success", "steps", "rows": [{"step", key: {"max_abs", "dim"}}], "peak": {key:
    {"max_abs", "dim", "step"}}, "first_above": {key: step or None}}``: ``first_above`` is the
    first step at which ``key`` reads beyond ``threshold`` (normalised demonstrations lie in
    [-1, 1]). ``hold_constant`` replaces the checkpoint normalizer's rule for constant
    outputs (:class:`wamlab.data.normalize.Normalizer`; None: as saved)."""
    policy, normalizer, _ = _load(run, device)
    if hold_constant is not None:
        normalizer = Normalizer.from_state_dict({**normalizer.state_dict(), "hold_constant": bool(hold_constant)})
    actor = (_ReplayActor if autopilot else _TracedActor)(policy, normalizer)
    recorder = _RecordingNormalizer(actor.adapter.normalizer)
    actor.adapter.normalizer = recorder
    success, res = _episode(actor, _StepOfEachRead(recorder), task, seed, max_steps, image_size)
    rows = [row for row in recorder.rows if "step" in row]
    peak: dict[str, Any] = {}
    first: dict[str, int | None] = {}
    for row in rows:
        for key, v in row.items():
            if key == "step":
                continue
            if key not in peak or v["max_abs"] > peak[key]["max_abs"]:
                peak[key] = {**v, "step": row["step"]}
            first.setdefault(key, None)
            if first[key] is None and v["max_abs"] > threshold:
                first[key] = row["step"]
    return {"policy": policy.name, "task": task, "seed": int(seed), "autopilot": bool(autopilot),
            "hold_constant": normalizer.hold_constant, "success": success, "steps": int(res.steps),
            "threshold": threshold, "peak": peak, "first_above": first, "rows": rows}


class _StepOfEachRead(RolloutHooks):
    """Labels each of the recorder's rows with the control step that read it."""

    def __init__(self, recorder: _RecordingNormalizer) -> None:
        self.recorder = recorder
        self._t = 0
        self._seen = 0

    def on_step(self, env, obs, info, action) -> None:
        for row in self.recorder.rows[self._seen:]:
            row["step"] = self._t
        self._seen = len(self.recorder.rows)
        self._t += 1
