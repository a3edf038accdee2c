"""One collection attempt: its start state, the scripted expert's rollout through
:func:`wamlab.sim.rollout.rollout`, and the per-frame recording of a dataset episode.

:func:`start_attempt` builds a fresh ``World`` at an attempt's start state with its reset
expert; :func:`probe_attempt` rolls it out without rendering (is it usable, did it
succeed?); :func:`record_episode` rolls it out with rendering and returns the frames of
the features of ``wamlab.data.collect.dataset_features``. Frame ``t`` is the observation
before action ``t``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from wamlab import keys
from wamlab.sim.env import MotionTracker
from wamlab.sim.experts import make_expert
from wamlab.sim.rollout import SETTLE_STEPS, ExpertActor, RolloutHooks, WorldStepper, rollout
from wamlab.sim.sceneflow import body_poses, sample_query_points, track_points, visibility
from wamlab.sim.transforms import mat_to_quat
from wamlab.sim.world import World

if TYPE_CHECKING:
    from wamlab.data.collect import CollectConfig

__all__ = ["FLOW_WINDOW", "NEXT_SUCCESS", "SETTLE_STEPS", "RolloutResult", "expert_rollout", "probe_attempt",
           "record_episode", "start_attempt"]

FLOW_WINDOW = 16  # FLOMO §3.2 window T (= wamlab.sim.sceneflow.FLOMO_WINDOW)
NEXT_SUCCESS = "next.success"  # LeRobot's spelling; belongs in wamlab.keys


def _env_state_names(world) -> list[str]:
    names = []
    for obj in world.task.scene.objects:
        names += [f"{obj}.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    for side in ("left", "right"):
        names += [f"{side}_palm.{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
    names += ["base.x", "base.y", "base.yaw"]
    if world.handles.door_qpos >= 0:
        names.append("door_angle")
    return names


def _env_state(world, priv: Mapping[str, Any]) -> np.ndarray:
    parts = [np.asarray(priv["objects"][o], np.float64) for o in world.task.scene.objects]
    for i in range(2):
        parts += [priv["ee_pos"][i], mat_to_quat(priv["ee_rot"][i])]
    parts.append(np.asarray(priv["base_pose"], np.float64))
    if world.handles.door_qpos >= 0:
        parts.append(np.array([priv["door_angle"]], np.float64))
    return np.concatenate(parts).astype(np.float32)


@dataclass
class RolloutResult:
    success: bool
    progress: float
    steps: int
    error: str | None
    subtask_done_steps: list[int | None]


class _FrameHooks(RolloutHooks):
    """``on_frame(world)`` before each action, ``on_action(world, action)`` after it."""

    def __init__(self, on_frame: Callable[[Any], None] | None, on_action: Callable[[Any, Any], None] | None):
        self.on_frame, self.on_action = on_frame, on_action

    def before_act(self, env, obs, info) -> None:
        if self.on_frame is not None:
            self.on_frame(env.world)

    def on_step(self, env, obs, info, action) -> None:
        if self.on_action is not None:
            self.on_action(env.world, action)


def expert_rollout(world, expert, limit: int, on_frame: Callable[[Any], None] | None = None,
                   on_action: Callable[[Any, Any], None] | None = None) -> RolloutResult:
    """Run ``expert`` (reset) in ``world`` (reset) through :func:`wamlab.sim.rollout.rollout`.

    Stops at success, ``limit`` control steps, a divergence, or ``SETTLE_STEPS`` steps after
    the expert is done; always takes at least one step. ``on_frame(world)`` runs before each
    action (the frame's observation), ``on_action(world, action)`` after it (``action`` is
    the robot's action, or the human's ``(hand_targets, closure, command)``).
    """
    res = rollout(WorldStepper(world, limit), ExpertActor(expert), (_FrameHooks(on_frame, on_action),),
                  settle_steps=SETTLE_STEPS)
    ok = res.error is None and bool(world.success())
    return RolloutResult(success=ok, progress=float(world.progress()), steps=int(world.steps),
                         error=res.error, subtask_done_steps=world.subtask_done_steps())


def start_attempt(cfg: CollectConfig, attempt: int, render: bool):
    """A fresh ``World`` at attempt ``attempt``'s start state, and its reset expert
    (``render``: the three dataset cameras; else only the head camera is set up)."""
    world = World(cfg.world_config(render=render))
    try:
        k = cfg.subtask_of(attempt)
        if k is None:
            world.reset(cfg.seed_of(attempt))
        else:
            world.set_state_for_subtask(k, cfg.seed_of(attempt))
        expert = make_expert(world)
        expert.reset(world)
    except BaseException:
        world.close()
        raise
    return world, expert


def probe_attempt(cfg: CollectConfig, attempt: int) -> dict[str, Any]:
    """Roll attempt ``attempt`` out without rendering: is it usable, did it succeed?"""
    base = {"attempt": int(attempt), "seed": cfg.seed_of(attempt), "subtask": cfg.subtask_of(attempt)}
    try:
        world, expert = start_attempt(cfg, attempt, render=False)
    except RuntimeError as exc:  # set_state_for_subtask: the expert failed an earlier subtask
        return {**base, "usable": False, "success": False, "reason": f"start state: {exc}"}
    try:
        res = expert_rollout(world, expert, cfg.step_limit())
    finally:
        world.close()
    return {**base, "usable": True, "success": res.success, "steps": res.steps,
            "reason": res.error or ("" if res.success else "not solved")}


class _Recorder:
    """Per-frame capture of one episode (the features of :func:`dataset_features`)."""

    def __init__(self, cfg: CollectConfig, world):
        self.cfg, self.world = cfg, world
        self.cols: dict[str, list] = {}
        self.motion = MotionTracker()
        self.query = None
        g = int(cfg.track_grid)
        self.n_points = g * g
        self.offset = world.task.segment or 0  # parent-task subtask indices for segment tasks

    def _put(self, key: str, value) -> None:
        self.cols.setdefault(key, []).append(value)

    def frame(self, world) -> None:
        cfg, r, d = self.cfg, world.renderer, world.data
        t = len(self.cols.get(keys.OBS_MOTION, []))
        head = None
        for cam in keys.CAMERAS:
            want_track = cfg.tracks and cam == "head"
            f = r.render(d, cam, rgb=True, depth=cfg.depth or want_track, segmentation=want_track)
            self._put(keys.image_key(cam), f.rgb)
            if cfg.depth:
                self._put(keys.depth_key(cam), f.depth)
            if cam == "head":
                head = f
        self._put(keys.camera_pose_key("head"), head.T_world_cam.astype(np.float32))
        self._put(keys.intrinsics_key("head"), head.K.astype(np.float32))
        kp = world.keypoints()
        m = self.motion.start(kp) if t == 0 else self.motion.update(kp)
        self._put(keys.OBS_MOTION, m.astype(np.float32))
        if not world.is_human:
            self._put(keys.OBS_STATE, np.asarray(world.state_vector(), np.float32))
        self._put(keys.OBS_ENV_STATE, _env_state(world, world.privileged()))
        n_sub = len(world.subtasks)
        k = min(world.subtask_index(), n_sub - 1)
        self._put(keys.SUBTASK_INDEX, k + self.offset)
        self._put(keys.SUBTASK, world.subtask_instructions[k])
        if cfg.tracks:
            self._tracks(world, t, head)

    def _tracks(self, world, t: int, head) -> None:
        xpos, xmat = body_poses(world.data)
        if t % FLOW_WINDOW == 0:
            g = int(self.cfg.track_grid)
            self.query = sample_query_points(head.depth, head.seg, head.K, head.T_world_cam,
                                             grid=(g, g), body_poses0=(xpos, xmat))
        q = self.query
        p = track_points(q, (xpos[None], xmat[None]))  # [1, n, 3]
        vis = visibility(p, head.depth[None], head.K, head.T_world_cam[None], head.seg[None], q.body)
        pts = np.full((self.n_points, 3), np.nan, np.float32)
        seen = np.zeros(self.n_points, bool)
        pts[q.grid_index] = p[0]
        seen[q.grid_index] = vis[0]
        self._put(keys.OBS_TRACKS, pts)
        self._put(keys.OBS_TRACKS_VISIBLE, seen)

    def action(self, world, a) -> None:
        dim = 16 if self.cfg.action_mode == "joint" else 17
        if world.is_human:
            self._put(keys.ACTION, np.zeros(dim, np.float32))
            self._put(keys.ACTION_AVAILABLE, False)
        else:
            self._put(keys.ACTION, np.asarray(a, np.float32))
            self._put(keys.ACTION_AVAILABLE, True)
        self._put(NEXT_SUCCESS, bool(world.success()))

    def frames(self, embodiment: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.cols.items():
            out[k] = v if k == keys.SUBTASK else np.stack([np.asarray(x) for x in v])
        out[keys.EMBODIMENT] = embodiment
        return out


def record_episode(cfg: CollectConfig, attempt: int) -> tuple[dict[str, Any], str, dict[str, Any]]:
    """Roll attempt ``attempt`` out with rendering: ``(frames, instruction, record)``."""
    world, expert = start_attempt(cfg, attempt, render=True)
    try:
        rec = _Recorder(cfg, world)
        k = cfg.subtask_of(attempt)
        instruction = world.instruction if k is None else world.subtask_instructions[k]
        res = expert_rollout(world, expert, cfg.step_limit(), on_frame=rec.frame, on_action=rec.action)
        frames = rec.frames(cfg.embodiment)
    finally:
        world.close()
    record = {"attempt": int(attempt), "seed": cfg.seed_of(attempt), "subtask": k,
              "instruction": instruction, "length": int(len(frames[keys.OBS_MOTION])),
              "success": res.success, "progress": res.progress, "error": res.error,
              "subtask_done_steps": res.subtask_done_steps}
    return frames, instruction, record
