"""Task transitions from the expert gate (RISE Sec. IV-C, Eq. 23-24) and the runtime.

**Signal.** With two experts (0 locomotion, 1 manipulation) the transition signal is a
short moving average ``gbar_t^(1)`` of the manipulation gate ``g_t^(1)`` over the last
``window`` control steps (fewer at the episode start).

**Regions** (Eq. 23, :func:`gate_regions`), for a threshold ``delta in (0.5, 1)``::

    y_t = 0 (locomotion-confident)   if gbar_t < 1 - delta
          1 (ambiguous)              if 1 - delta <= gbar_t <= delta
          2 (manipulation-confident) if gbar_t > delta

**Rule** (Eq. 24, :func:`transition_events`): a transition fires at ``t`` iff
``y_{t-1} in {0, 2}`` and ``y_t = 1`` -- entering the ambiguous region from a confident
one. Leaving the ambiguous region is ignored, and so is the first step (no ``y_{-1}``).
:class:`GatingTransitionDetector` is the online form (one ``update`` per step), equal to
the offline functions on the same trace (tested).

**Runtime** (:func:`run_subtask_sequence`): a long-horizon rollout that gives the policy
one *subtask* instruction at a time -- the only instructions a segmented dataset has --
and advances to the next predefined one (Sec. IV-C, "the system advances to the next
predefined subtask instruction") either when the detector fires (``"gating"``: RISE) or
when the simulator's check of the current subtask first holds (``"oracle"``: the human
operator that triggers transitions for GR00T and RISE w/o warm-up in Sec. V-D). On an
advance the action queue is flushed, so the next chunk already sees the new instruction.
The long-horizon instruction is never shown to the policy. The gate is evaluated every
control step (backbone + meta-controller only; chunks are still predicted every
``n_action_steps``). :func:`match_transitions` scores detections against the true
subtask boundaries (precision / recall within a tolerance).
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from wamlab import keys
from wamlab.metrics import task_progress
from wamlab.processor import ObservationAdapter
from wamlab.rng import seed_all
from wamlab.sim.env import WamEnv
from wamlab.sim.rollout import rollout

__all__ = [
    "AMBIGUOUS",
    "LOCO",
    "MANIP",
    "GatingTransitionDetector",
    "RolloutTrace",
    "gate_regions",
    "match_transitions",
    "moving_average",
    "run_subtask_sequence",
    "transition_events",
]

LOCO, AMBIGUOUS, MANIP = 0, 1, 2


def _check_delta(delta: float) -> float:
    if not 0.5 < float(delta) < 1.0:
        raise ValueError(f"delta must be in (0.5, 1), got {delta!r}")
    return float(delta)


def moving_average(trace: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start): ``[T]``."""
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    x = np.asarray(trace, dtype=np.float64).reshape(-1)
    out = np.empty_like(x)
    for t in range(len(x)):
        out[t] = x[max(0, t - window + 1): t + 1].mean()
    return out


def gate_regions(gbar: Sequence[float] | np.ndarray, delta: float) -> np.ndarray:
    """Eq. 23: region label per step (0 locomotion, 1 ambiguous, 2 manipulation) ``[T]``."""
    delta = _check_delta(delta)
    g = np.asarray(gbar, dtype=np.float64)
    # g < 1 - delta written as 1 - g > delta: exact at the threshold (1 - 0.7 != 0.3 in floats)
    return np.where(1.0 - g > delta, LOCO, np.where(g > delta, MANIP, AMBIGUOUS)).astype(np.int64)


def transition_events(gate: Sequence[float] | np.ndarray, delta: float, window: int = 1) -> list[int]:
    """Eq. 24 on a raw manipulation-gate trace: steps ``t`` where ``y_{t-1} in {0, 2}``
    and ``y_t = 1`` (after the ``window``-step moving average)."""
    y = gate_regions(moving_average(gate, window), delta)
    return [t for t in range(1, len(y)) if y[t - 1] != AMBIGUOUS and y[t] == AMBIGUOUS]


class GatingTransitionDetector:
    """Online Eq. 23-24: ``update(g1) -> bool`` once per control step."""

    def __init__(self, delta: float, window: int) -> None:
        self.delta = _check_delta(delta)
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        self.window = window
        self.reset()

    def reset(self) -> None:
        self._recent: deque[float] = deque(maxlen=self.window)
        self.region: int | None = None
        self.gbar: float | None = None

    def update(self, g1: float) -> bool:
        """Add the manipulation gate of this step; True iff a transition fires now."""
        self._recent.append(float(g1))
        self.gbar = float(np.mean(self._recent))
        region = int(gate_regions([self.gbar], self.delta)[0])
        fired = self.region is not None and self.region != AMBIGUOUS and region == AMBIGUOUS
        self.region = region
        return fired


def match_transitions(detected: Sequence[int], boundaries: Sequence[int], tolerance: int) -> dict[str, Any]:
    """Greedy one-to-one matching of detections to true boundaries within ``tolerance`` steps.

    Boundaries are taken in order; each takes the nearest unmatched detection with
    ``|t_det - t_true| <= tolerance``. Returns ``tp``, ``fp``, ``fn``, ``precision``
    (``tp / detections``, None without detections), ``recall`` (``tp / boundaries``, None
    without boundaries) and the signed ``lags`` (detection - boundary) of the matches.
    """
    det = sorted(int(d) for d in detected)
    used = [False] * len(det)
    lags = []
    for b in sorted(int(x) for x in boundaries):
        best, best_d = None, None
        for j, d in enumerate(det):
            if not used[j] and abs(d - b) <= tolerance and (best_d is None or abs(d - b) < best_d):
                best, best_d = j, abs(d - b)
        if best is not None:
            used[best] = True
            lags.append(det[best] - b)
    tp = len(lags)
    return {"tp": tp, "fp": len(det) - tp, "fn": len(boundaries) - tp,
            "precision": tp / len(det) if det else None,
            "recall": tp / len(boundaries) if len(boundaries) else None, "lags": lags}


# ----------------------------------------------------------------------------------
# runtime


@dataclasses.dataclass
class RolloutTrace:
    """One long-horizon rollout with subtask instructions (see the module docstring).

    ``boundaries``: steps at which subtasks ``0 .. S-2`` were completed (the true
    transitions; only those that happened). ``detections``: steps at which the runtime
    advanced the instruction. ``gate [T, M]``, ``gbar [T]`` (moving-averaged manipulation
    gate; NaN for M = 1), ``instruction_index [T]`` and ``subtask_index [T]`` (the world's
    current subtask) per control step; ``frames``: head-camera images of the steps in
    ``frame_steps`` (with ``keep_frames``).
    """

    task: str
    seed: int
    transitions: str
    success: bool
    progress: float
    steps: int
    subtasks_done: list[bool]
    subtask_done_steps: list[int | None]
    instructions: list[str]
    boundaries: list[int]
    detections: list[int]
    triggers: list[int]
    gate: list[list[float]]
    gbar: list[float]
    instruction_index: list[int]
    subtask_index: list[int]
    long_instruction: str = ""
    object: str | None = None
    goal: str | None = None
    error: str | None = None
    frames: list[np.ndarray] | None = None
    frame_steps: list[int] | None = None

    def to_dict(self, frames: bool = False) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("frames")
        if frames and self.frames is not None:
            d["frames"] = [np.asarray(f).tolist() for f in self.frames]
        return d


def run_subtask_sequence(policy: Any, task: str, *, seed: int, transitions: str = "gating",
                         normalizer: Any = None, max_steps: int | None = None, image_size: int = 64,
                         randomize: Sequence[str] | None = None, delta: float | None = None,
                         window: int | None = None, keep_frames: bool = False, frame_stride: int = 1,
                         on_step: Any = None) -> RolloutTrace:
    """Roll ``policy`` out on ``task`` (a multi-subtask task) with subtask instructions.

    Args:
        policy: a :class:`~wamlab.models.rise.model.RISEPolicy` (any M; ``"gating"`` needs
            M = 2) in eval mode.
        task: task name (e.g. ``MovePick``, ``PickMovePlace``, ``MovePickMovePlace``).
        seed: episode seed (the env's reset seed and the global RNGs').
        transitions: ``"gating"`` (Eq. 23-24 on the policy's gate) or ``"oracle"``.
        normalizer: the training normalizer (a ``Normalizer`` or its state dict) or None.
        max_steps: step limit (None: the task's).
        delta, window: override the config's ``transition_delta`` / ``transition_window``.
        keep_frames: keep head-camera frames every ``frame_stride`` steps.
        on_step: optional ``on_step(t, obs, info, gate)`` callback (e.g. logging).
    """
    if transitions not in ("gating", "oracle"):
        raise ValueError(f"transitions must be 'gating' or 'oracle', got {transitions!r}")
    cfg = policy.config
    m = int(cfg.n_experts)
    if transitions == "gating" and m != 2:
        raise ValueError(f"gating transitions need a two-expert policy (Sec. IV-C), this one has {m}")
    detector = GatingTransitionDetector(cfg.transition_delta if delta is None else delta,
                                        cfg.transition_window if window is None else window)
    seed_all(int(seed))  # the policy's flow noise draws from torch's global RNG
    env = WamEnv(task, action_mode="joint", cameras=tuple(cfg.cameras) or ("head",), image_size=image_size,
                 randomize=randomize, max_steps=max_steps)
    adapter = ObservationAdapter.for_policy(policy, normalizer)
    try:
        obs, info = env.reset(seed=int(seed))
        world = env.world
        instructions = list(world.subtask_instructions)
        n_sub = len(instructions)
        if world.instruction in instructions and n_sub > 1:
            raise AssertionError(f"{task}: its long-horizon instruction is also a subtask instruction")
        policy.reset()
        actor = _SubtaskSequencer(policy, adapter, detector, instructions, transitions, keep_frames=keep_frames,
                                  frame_stride=frame_stride, on_step=on_step)
        res = rollout(env, actor, obs=obs, info=info, check_finite=True)
        done = [bool(x) for x in world.subtasks_done()]
        done_steps = [None if s is None else int(s) for s in world.subtask_done_steps()]
        boundaries = [s for s in done_steps[:-1] if s is not None]
        params = world.params
        return RolloutTrace(
            task=task, seed=int(seed), transitions=transitions,
            success=bool(world.success()) and res.error is None,
            progress=task_progress(done), steps=res.steps, subtasks_done=done, subtask_done_steps=done_steps,
            instructions=instructions, boundaries=boundaries, detections=actor.detections,
            triggers=actor.triggers, gate=actor.gates, gbar=actor.gbars, instruction_index=actor.inst_idx,
            subtask_index=actor.sub_idx, long_instruction=str(world.instruction), object=params.get("object"),
            goal=params.get("goal"), error=res.error,
            frames=actor.frames if keep_frames else None, frame_steps=actor.frame_steps if keep_frames else None)
    finally:
        env.close()


class _SubtaskSequencer:
    """The actor of :func:`run_subtask_sequence`: per control step it reads the policy's
    gate, advances the subtask instruction (on a gating event, or on the simulator's
    subtask index for ``"oracle"``), records the trace and returns the policy's action."""

    def __init__(self, policy: Any, adapter: ObservationAdapter, detector: GatingTransitionDetector,
                 instructions: list[str], transitions: str, *, keep_frames: bool, frame_stride: int,
                 on_step: Any) -> None:
        self.policy, self.adapter, self.detector = policy, adapter, detector
        self.instructions, self.transitions = instructions, transitions
        self.keep_frames, self.frame_stride, self.on_step = keep_frames, frame_stride, on_step
        cfg = policy.config
        self.m, self.loco = int(cfg.n_experts), int(cfg.locomotion_expert)
        self.camera = cfg.cameras[0] if cfg.cameras else "head"
        self.k = 0
        self.t = 0
        self.gates, self.gbars, self.inst_idx, self.sub_idx = [], [], [], []
        self.detections, self.triggers = [], []
        self.frames, self.frame_steps = [], []

    def act(self, env: Any, obs: Any, info: Any) -> np.ndarray:
        policy, adapter, detector, m, t = self.policy, self.adapter, self.detector, self.m, self.t
        n_sub = len(self.instructions)
        adapter.push(obs)
        batch = adapter.batch(self.instructions[self.k])
        g = policy.gate(batch)[0].detach().cpu().double().numpy() if m > 1 else np.ones(1)
        g1 = float(1.0 - g[self.loco]) if m == 2 else float("nan")
        fired = detector.update(g1) if m == 2 else False
        advance = False
        if self.transitions == "gating":
            if fired:
                self.triggers.append(t)
                advance = self.k < n_sub - 1
        else:
            if fired:
                self.triggers.append(t)
            advance = self.k < n_sub - 1 and int(info["subtask_index"]) > self.k
        if advance:
            self.k = (min(self.k + 1, n_sub - 1) if self.transitions == "gating"
                      else min(int(info["subtask_index"]), n_sub - 1))
            self.detections.append(t)
            policy.reset()  # flush the queued chunk of the previous instruction
            batch = adapter.batch(self.instructions[self.k])
        self.gates.append([float(x) for x in g])
        self.gbars.append(float(detector.gbar) if m == 2 else float("nan"))
        self.inst_idx.append(self.k)
        self.sub_idx.append(int(info["subtask_index"]))
        if self.keep_frames and t % max(1, int(self.frame_stride)) == 0:
            self.frames.append(np.asarray(obs["images"][self.camera], np.uint8).copy())
            self.frame_steps.append(t)
        if self.on_step is not None:
            self.on_step(t, obs, info, g)
        with torch.inference_mode():
            action = adapter.action(policy.select_action(batch))
        self.t += 1
        return action


def rerun_episode(trace: RolloutTrace) -> dict[str, Any]:
    """A :func:`wamlab.viz.rerun_log.log_episode` mapping of a rollout kept with frames
    every step: head images, the gate as a time series, subtask labels."""
    if trace.frames is None or len(trace.frames) != len(trace.gate):
        raise ValueError("rerun_episode: run the rollout with keep_frames=True and frame_stride=1")
    return {
        keys.image_key("head"): np.stack(trace.frames),
        "gating": np.asarray(trace.gate, np.float64),
        keys.SUBTASK_INDEX: np.asarray(trace.instruction_index),
        keys.SUBTASK: np.asarray([trace.instructions[i] for i in trace.instruction_index], dtype=object),
    }


__all__ += ["rerun_episode"]
