"""``World``: one task in one compiled MuJoCo world, for the robot or the human.

DESIGN.md, "Simulation". A ``World`` owns its ``MjModel`` (grasp assist writes
``model.eq_data``, so models are never shared), its embodiment (``G1Robot`` or
``HumanBody``), a ``Renderer`` for the requested cameras, and the task bookkeeping
(ordered subtasks, latched done flags, task progress).

Control: one ``apply_action`` (robot) or ``apply_human`` (human) call is one control
step of ``control_dt = 0.05`` s = 25 physics steps of 0.002 s.

Randomisation axes (``RANDOMIZATION_AXES``), all drawn from ``reset(seed)``:

* ``position``: start (dx, dy) of the task's movable objects on their supports
  (task's ``object_radius`` or custom sampler), the body's start pose within the
  task's ``start_radius`` / ``start_yaw`` (or the task's ``start_sampler``), the
  cabinet door's start angle;
* ``object``: object appearance (hue / saturation / value jitter of the objects;
  colour-coded ones keep their class) -- object OOD of FLOMO / LaST;
* ``background``: floor / wall textures and tints, fixture colours, lighting;
* ``camera``: the embodiment cameras' poses jittered (1 cm, 2 deg);
* ``distractors``: 2-4 random primitives on table_a. Build-time: the world is
  rebuilt (new ``model``, ``data``, ``renderer``, ``embodiment``) whenever the
  distractor draw differs from the current build; read those attributes after reset.

The task parameters (RISE's target object and goal, ...) are drawn per seed always.
Without a seed, ``reset`` draws fresh entropy.

Human grasping (``apply_human``): a hand whose closure passes 0.5 attaches the nearest
graspable object whose surface is within 6 cm of its palm centre; it is carried
kinematically (its free joint written from the palm pose, gravity compensated), one
object per hand, and released (falls under physics) when the closure drops below 0.5.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from wamlab.errors import ConfigError, SimError
from wamlab.sim import scene
from wamlab.sim.embodiment import EMBODIMENT_HUMAN, EMBODIMENT_ROBOT, Keypoints
from wamlab.sim.experts import reach_subtask
from wamlab.sim.human import HumanBody
from wamlab.sim.render import Renderer
from wamlab.sim.robot import G1Robot
from wamlab.sim.tasks import Subtask, TaskSpec, get_task
from wamlab.sim.transforms import axis_angle_to_mat, mat_to_quat, quat_to_mat

RANDOMIZATION_AXES = ("object", "background", "position", "camera", "distractors")
ACTION_MODES = ("joint", "ee")
CONTROL_DT = 0.05
SIDES = ("left", "right")
HUMAN_CAPTURE = 0.06  # m, palm centre to object surface for a human grasp
MAX_QVEL = 200.0  # |qvel| above this counts as diverged

SubtaskDriver = Callable[["World", int], None]
"""Brings a freshly reset world to the start of subtask ``k``: steps it until
``subtask_index() == k``."""


@dataclass
class WorldConfig:
    """What to simulate: task, body, action interface, randomisation and sensors."""

    task: str
    embodiment: str = EMBODIMENT_ROBOT  # or "human"
    action_mode: str = "joint"  # "joint" (16) or "ee" (17); ignored for the human
    randomize: tuple[str, ...] = ("position",)
    cameras: tuple[str, ...] = ("head", "wrist_left", "wrist_right")
    image_size: int = 64
    depth: bool = False
    segmentation: bool = False
    max_steps: int | None = None  # None: the task's default

    def __post_init__(self):
        if not isinstance(self.task, str):
            raise ConfigError(f"task must be a task name (str), got {self.task!r}")
        try:
            get_task(self.task)  # ValueError listing the known names
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if self.embodiment not in (EMBODIMENT_ROBOT, EMBODIMENT_HUMAN):
            raise ConfigError(f"embodiment must be 'robot' or 'human', got {self.embodiment!r}")
        if self.action_mode not in ACTION_MODES:
            raise ConfigError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if isinstance(self.randomize, str):
            self.randomize = (self.randomize,)
        self.randomize = tuple(self.randomize)
        bad = [a for a in self.randomize if a not in RANDOMIZATION_AXES]
        if bad:
            raise ConfigError(f"randomize: unknown axes {bad}; known: {list(RANDOMIZATION_AXES)}")
        if isinstance(self.cameras, str):
            self.cameras = (self.cameras,)
        self.cameras = tuple(self.cameras)
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"cameras: duplicate names in {self.cameras}")
        if not isinstance(self.image_size, (int, np.integer)) or not 8 <= self.image_size <= 1024:
            raise ConfigError(f"image_size must be an int in [8, 1024], got {self.image_size!r}")
        if self.max_steps is not None and (
            not isinstance(self.max_steps, (int, np.integer)) or self.max_steps <= 0
        ):
            raise ConfigError(f"max_steps must be a positive int or None, got {self.max_steps!r}")


@dataclass
class _Carry:
    body: int
    qadr: int
    dof: int
    rel_pos: np.ndarray
    rel_rot: np.ndarray
    gravcomp: float
    name: str


class World:
    """One task world (see the module docstring).

    ``subtask_driver`` reaches a later subtask's start state for segment tasks and
    ``set_state_for_subtask``; the default runs the scripted expert (``experts.reach_subtask``).
    """

    def __init__(self, config: WorldConfig, subtask_driver: SubtaskDriver = reach_subtask):
        if not isinstance(config, WorldConfig):
            raise TypeError(f"World needs a WorldConfig, got {type(config).__name__}")
        self.config = config
        self.subtask_driver = subtask_driver
        self.task: TaskSpec = get_task(config.task)
        self.control_dt = CONTROL_DT
        self.max_steps = config.max_steps or self.task.max_steps
        self.model = self.data = self.renderer = self.embodiment = None
        self._build_key = None
        self.params: dict = dict(self.task.defaults)
        self.subtasks: list[Subtask] = []
        self.instruction = ""
        self.subtask_instructions: list[str] = []
        self.steps = 0
        self.seed: int | None = None
        self.reset(seed=0)

    # ------------------------------------------------------------------ building

    @property
    def action_dim(self) -> int:
        if self.config.embodiment == EMBODIMENT_HUMAN:
            return 0
        return 16 if self.config.action_mode == "joint" else 17

    @property
    def is_human(self) -> bool:
        return self.config.embodiment == EMBODIMENT_HUMAN

    def _scene_config(self, key) -> scene.SceneConfig:
        n, seed = key
        return replace(self.task.scene, n_distractors=n, distractor_seed=seed)

    def _build(self, key) -> None:
        if self.renderer is not None:
            self.renderer.close()
        emb = HumanBody() if self.is_human else G1Robot()
        start = self.task.start
        self.model, self.data, self.handles = scene.compile_world(
            self._scene_config(key), emb, robot_pos=start[:2], robot_yaw=start[2]
        )
        self.embodiment = emb
        cams = {}
        for c in self.config.cameras:
            if c in emb.cameras:
                cams[c] = emb.cameras[c]
            elif mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, f"cam/{c}") >= 0:
                cams[c] = f"cam/{c}"
            elif mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) >= 0:
                cams[c] = c
            else:
                known = sorted(emb.cameras) + [n[4:] for n in self.handles.cameras]
                raise ConfigError(f"cameras: unknown camera {c!r}; known: {known}")
        s = int(self.config.image_size)
        self.renderer = Renderer(self.model, cams, width=s, height=s)
        self._cam_ids = [
            self.renderer.camera_id(c) for c in self.renderer.cameras if c in emb.cameras
        ]
        self._cam_default = (self.model.cam_pos.copy(), self.model.cam_quat.copy())
        self._gravcomp0 = self.model.body_gravcomp.copy()
        self._graspables = list(self.handles.objects)  # scene objects + distractors (free bodies)
        self._graspable_geoms = {}
        for name in self._graspables:
            bid = self.model.body(name).id
            self._graspable_geoms[name] = [
                g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == bid
            ]
        if not self.is_human:
            self._hand_bodies = {}
            for side in SIDES:
                root = emb.grasp.hand_body[side]
                ids = set()
                for b in range(self.model.nbody):
                    a = b
                    while a not in (0, root):
                        a = int(self.model.body_parentid[a])
                    if a == root:
                        ids.add(b)
                self._hand_bodies[side] = ids
        # Round objects get rolling friction (condim 6), so a touched apple does not roll off the table.
        for name in ("apple", "bottle", "can", "cup"):
            for g in self._graspable_geoms.get(name, []):
                self.model.geom_condim[g] = 6
                self.model.geom_friction[g, 1:] = [0.01, 0.002]
        self._human_pushes = self.is_human and any(
            st.kind in ("push", "close_door") for st in self.task.subtasks
        )
        self._build_key = key

    # ------------------------------------------------------------------ reset

    def reset(self, seed: int | None = None) -> None:
        """Sample the randomisation from ``seed``, (re)build if needed, place everything, settle."""
        if seed is not None and (not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ConfigError(f"seed must be a non-negative int or None, got {seed!r}")
        self.seed = None if seed is None else int(seed)
        ss = np.random.SeedSequence(self.seed)
        r_param, r_build, r_pos, r_obj, r_bg, r_cam = (
            np.random.default_rng(s) for s in ss.spawn(6)
        )
        axes = set(self.config.randomize)
        task = self.task
        parent = get_task(task.segment_of) if task.segment_of else task
        self.params = parent.sample_params(r_param)

        key = (0, None)
        if "distractors" in axes:
            key = (int(r_build.integers(2, 5)), int(r_build.integers(2**31)))
        if key != self._build_key:
            self._build(key)
        m, d, h = self.model, self.data, self.handles

        mujoco.mj_resetData(m, d)
        m.body_gravcomp[:] = self._gravcomp0
        scene.restore_appearance(m, h)
        m.cam_pos[:], m.cam_quat[:] = self._cam_default
        self._carry: dict[str, _Carry | None] = {s: None for s in SIDES}

        # object placements
        placements = {o: task.scene.placement(o) for o in task.scene.objects}
        if "position" in axes:
            if parent.sampler is not None:
                placements.update(parent.sampler(r_pos, parent, self.params))
            else:
                for o in parent.movable:
                    sup, dx, dy, yaw = placements[o]
                    ndx, ndy = scene.sample_on_support(
                        r_pos, sup, (dx, dy), parent.object_radius, margin=0.08
                    )
                    placements[o] = (sup, ndx, ndy, yaw + float(r_pos.uniform(-0.3, 0.3)))
        for o, (sup, dx, dy, yaw) in placements.items():
            scene.place_on_support(m, d, o, sup, dx, dy, yaw)
        self._placements = placements
        # body start
        x, y, yaw = parent.start
        if "position" in axes:
            if parent.start_sampler is not None:
                x, y, yaw = parent.start_sampler(r_pos, parent, self.params, placements)
            else:
                (x, y), yaw = scene.sample_robot_start(
                    r_pos, (x, y), yaw, parent.start_radius, parent.start_yaw
                )
        if parent.door_angle is not None and h.door_qpos >= 0:
            lo, hi = parent.door_angle
            angle = float(r_pos.uniform(lo, hi)) if "position" in axes else 0.5 * (lo + hi)
            scene.set_door_angle(m, d, angle)
        elif h.door_qpos >= 0:
            scene.set_door_angle(m, d, task.scene.door_angle)
        # appearance
        if "object" in axes:
            scene.randomize_colors(m, h, r_obj, objects=True, fixtures=False)
        if "background" in axes:
            scene.randomize_colors(m, h, r_bg, objects=False, fixtures=True)
            scene.randomize_background(m, h, r_bg)
            scene.randomize_lighting(m, h, r_bg)
        if "camera" in axes:
            for cid in self._cam_ids:
                m.cam_pos[cid] = self._cam_default[0][cid] + r_cam.normal(0.0, 0.01, 3)
                axis = r_cam.normal(size=3)
                axis *= math.radians(2.0) * r_cam.uniform(0.5, 1.0) / np.linalg.norm(axis)
                m.cam_quat[cid] = mat_to_quat(
                    quat_to_mat(self._cam_default[1][cid]) @ axis_angle_to_mat(axis)
                )

        mujoco.mj_forward(m, d)
        self.embodiment.reset(m, d, np.array([x, y]), float(yaw))
        scene.settle(m, d, 0.3)
        mujoco.mj_forward(m, d)

        self.steps = 0
        self.segment: int | None = None
        self._start_subtasks(parent.instantiate(self.params))
        if task.segment_of is not None:
            self._reach_subtask(task.segment)
            sub = self.subtasks[task.segment]
            self._start_subtasks(([sub], sub.instruction))

    def _start_subtasks(self, built) -> None:
        subs, text = built
        self.subtasks = list(subs)
        self.instruction = text
        self.subtask_instructions = [s.instruction for s in self.subtasks]
        self._done = [False] * len(self.subtasks)
        self._done_step: list[int | None] = [None] * len(self.subtasks)
        self._ref_z: dict[str, float] = {}
        self._activate()
        self._update_progress()

    def _activate(self) -> None:
        k = self.subtask_index()
        if k < len(self.subtasks):
            for o in self.subtasks[k].objects:
                self._ref_z[o] = float(self.data.xpos[self.handles.objects[o]][2])

    def _update_progress(self) -> None:
        while (k := self.subtask_index()) < len(self.subtasks) and self.subtasks[k].check(self):
            self._done[k] = True
            self._done_step[k] = self.steps
            self._activate()

    def _reach_subtask(self, k: int) -> None:
        """Run the subtask driver through subtasks ``0..k-1``; the step counter restarts at 0."""
        self.subtask_driver(self, k)
        self.steps = 0

    def set_state_for_subtask(self, k: int, rng=None) -> None:
        """Segmented mode (RISE §V-C): the start state of subtask ``k`` of this task.

        Resets (seed drawn from ``rng``: an ``np.random.Generator``, an int seed, or None),
        then runs the subtask driver (the scripted expert by default) through subtasks
        ``0..k-1`` (not recorded; step counter restarts at 0). Subtasks before ``k`` count
        as done; ``success()`` then means "subtask k done" (``segment`` = k) until the next
        reset.
        """
        if self.task.segment_of is not None:
            raise ConfigError(
                f"{self.task.name!r} is already a segment task; use its parent {self.task.segment_of!r}"
            )
        if not 0 <= int(k) < len(self.task.subtasks):
            raise ConfigError(f"subtask index k must be in [0, {len(self.task.subtasks)}), got {k}")
        if isinstance(rng, np.random.Generator):
            seed = int(rng.integers(2**31))
        else:
            seed = rng
        self.reset(seed)
        self._reach_subtask(int(k))
        self.segment = int(k)

    # ------------------------------------------------------------------ stepping

    def apply_action(self, action: np.ndarray) -> None:
        """One control step of the robot (layout ``G1Robot.action_layout(config.action_mode)``)."""
        if self.is_human:
            raise SimError("apply_action: the human embodiment has no actions; use apply_human")
        a = np.asarray(action, dtype=np.float64)
        n = self.action_dim
        if a.shape != (n,):
            raise SimError(
                f"action must have shape ({n},) for action_mode {self.config.action_mode!r}, got shape {a.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise SimError(f"action contains NaN or inf at indices {bad.tolist()}")
        self.embodiment.apply_action(
            self.model, self.data, a, self.control_dt, self.config.action_mode
        )
        self._physics()

    def apply_human(
        self, hand_targets: np.ndarray | None, closure: np.ndarray, command: np.ndarray
    ) -> None:
        """One control step of the human: palm targets [2, 3] (None / NaN row = rest), closure [2], (vx, vy, yaw_rate)."""
        if not self.is_human:
            raise SimError("apply_human: this world's embodiment is the robot; use apply_action")
        if hand_targets is not None:
            t = np.asarray(hand_targets, dtype=np.float64)
            if t.shape != (2, 3):
                raise SimError(f"hand_targets must have shape (2, 3), got shape {t.shape}")
            if np.isinf(t).any() or any(np.isnan(r).any() and not np.isnan(r).all() for r in t):
                raise SimError("hand_targets rows must be finite or all-NaN (rest)")
            hand_targets = t
        c = np.asarray(closure, dtype=np.float64)
        if c.shape != (2,):
            raise SimError(f"closure must have shape (2,), got shape {c.shape}")
        if not np.isfinite(c).all():
            raise SimError("closure contains NaN or inf")
        cmd = np.asarray(command, dtype=np.float64)
        if cmd.shape != (3,):
            raise SimError(
                f"command must have shape (3,) (vx, vy, yaw_rate), got shape {cmd.shape}"
            )
        if not np.isfinite(cmd).all():
            raise SimError("command contains NaN or inf")
        m, d, hb = self.model, self.data, self.embodiment
        hb.hand_targets[:] = np.nan if hand_targets is None else hand_targets
        hb.closure[:] = np.clip(c, 0.0, 1.0)
        before = d.site_xpos[hb._palm].copy()
        hb.locomote(m, d, cmd, self.control_dt)  # IK (warm-started) + carry of its own held object
        if self._human_pushes:
            self._human_push(before, d.site_xpos[hb._palm].copy())
        self._human_grasp(c)
        self._carry_objects()
        mujoco.mj_forward(m, d)
        self._physics(carry=True)

    def _physics(self, carry: bool = False) -> None:
        m, d = self.model, self.data
        n = max(1, int(round(self.control_dt / m.opt.timestep)))
        for _ in range(n):
            mujoco.mj_step(m, d)
        if carry:
            self._carry_objects()
            mujoco.mj_forward(m, d)
        self.steps += 1
        if self.diverged() is None:
            self._update_progress()

    # ------------------------------------------------------------------ human grasp

    def _human_grasp(self, closure) -> None:
        m, d, hb = self.model, self.data, self.embodiment
        for i, side in enumerate(SIDES):
            cur = self._carry[side]
            if cur is not None and closure[i] < 0.5:
                m.body_gravcomp[cur.body] = cur.gravcomp
                d.qvel[cur.dof : cur.dof + 6] = 0.0
                self._carry[side] = None
            elif cur is None and closure[i] > 0.5:
                palm_site = hb._palm[i]
                palm = d.site_xpos[palm_site]
                taken = {c.name for c in self._carry.values() if c is not None}
                best, best_d = None, HUMAN_CAPTURE
                for name, geoms in self._graspable_geoms.items():
                    if name in taken:
                        continue
                    dist = min(
                        np.linalg.norm(d.geom_xpos[g] - palm) - m.geom_rbound[g] for g in geoms
                    )
                    if dist < best_d:
                        best, best_d = name, dist
                if best is None:
                    continue
                bid = self.handles.objects[best]
                r = d.site_xmat[palm_site].reshape(3, 3)
                self._carry[side] = _Carry(
                    body=bid, qadr=self.handles.object_qpos[best], dof=self.handles.object_dof[best],
                    rel_pos=r.T @ (d.xpos[bid] - palm), rel_rot=r.T @ d.xmat[bid].reshape(3, 3),
                    gravcomp=float(self._gravcomp0[bid]), name=best,
                )  # fmt: skip
                m.body_gravcomp[bid] = 1.0

    def _human_push(self, before: np.ndarray, after: np.ndarray) -> None:
        """Kinematic pushing for the (non-colliding) human: a palm moving into a free object or the
        cabinet door carries it along by the palm's displacement (horizontal part, towards the object)."""
        m, d = self.model, self.data
        held = {c.name for c in self._carry.values() if c is not None}
        for p0, p1 in zip(before, after):
            step = p1 - p0
            step[2] = 0.0
            if np.linalg.norm(step) < 1e-6:
                continue
            for name in self._graspables:
                if name in held:
                    continue
                bid = self.handles.objects[name]
                rel = d.xpos[bid] - p1
                radius = max(float(m.geom_rbound[g]) for g in self._graspable_geoms[name])
                if (
                    abs(rel[2]) < 0.06
                    and np.linalg.norm(rel[:2]) < 0.6 * radius + 0.05
                    and rel[:2] @ step[:2] > 0
                ):
                    a = self.handles.object_qpos[name]
                    d.qpos[a : a + 3] += step
                    d.qvel[self.handles.object_dof[name] : self.handles.object_dof[name] + 6] = 0.0
            if self.handles.door_qpos >= 0:
                hinge = d.xpos[m.body("cabinet/door").id]
                theta = float(d.qpos[self.handles.door_qpos])
                rel = p1 - hinge
                u = np.array([-math.sin(theta), math.cos(theta), 0.0])
                n_out = np.array([-math.cos(theta), -math.sin(theta), 0.0])
                r = float(rel @ u)
                if (
                    0.1 < r < 0.62
                    and -0.05 < rel[2] + 0.31 < 0.7
                    and -0.01 < float(rel @ n_out) < 0.05
                    and step @ n_out < 0
                ):
                    new = max(0.0, theta + float(step @ n_out) / r)
                    d.qpos[self.handles.door_qpos] = new
                    d.qvel[m.jnt_dofadr[self.handles.door_joint]] = 0.0

    def _carry_objects(self) -> None:
        d, hb = self.data, self.embodiment
        for i, side in enumerate(SIDES):
            c = self._carry[side]
            if c is None:
                continue
            site = hb._palm[i]
            r = d.site_xmat[site].reshape(3, 3)
            d.qpos[c.qadr : c.qadr + 3] = d.site_xpos[site] + r @ c.rel_pos
            d.qpos[c.qadr + 3 : c.qadr + 7] = mat_to_quat(r @ c.rel_rot)
            d.qvel[c.dof : c.dof + 6] = 0.0

    # ------------------------------------------------------------------ queries

    def held(self) -> dict[str, str | None]:
        """Object held by each hand ("left", "right"), None if empty."""
        if self.is_human:
            return {s: (None if c is None else c.name) for s, c in self._carry.items()}
        return self.embodiment.grasp.grasped()

    def base_pose(self) -> np.ndarray:
        """Heading frame (x, y, yaw) of the body on the floor."""
        if self.is_human:
            return self.embodiment.pose
        return self.embodiment.integrator.pose.copy()

    def heading_rot(self) -> np.ndarray:
        yaw = self.base_pose()[2]
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def ee_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of the ``side`` palm centre."""
        if self.is_human:
            i = SIDES.index(side)
            sid = self.embodiment._palm[i]
            return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()
        return self.embodiment.ee_pose(self.model, self.data, side)

    def object_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.handles.objects[name]].copy()

    def object_lift(self, name: str) -> float:
        """Height gained by ``name`` since its current subtask began (0 if unknown)."""
        z0 = self._ref_z.get(name)
        return 0.0 if z0 is None else float(self.data.xpos[self.handles.objects[name]][2] - z0)

    def region_centre(self, region: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre, half extents, rotation) of region ``region``."""
        sid = scene.region_site_id(self.model, region)
        return (self.data.site_xpos[sid].copy(), self.model.site_size[sid].copy(),
                self.data.site_xmat[sid].reshape(3, 3).copy())  # fmt: skip

    def subtask_index(self) -> int:
        """Index of the current (first not done) subtask; ``len(subtasks)`` when all are done."""
        for i, done in enumerate(self._done):
            if not done:
                return i
        return len(self._done)

    def subtasks_done(self) -> list[bool]:
        return list(self._done)

    def subtask_done_steps(self) -> list[int | None]:
        """Control step at which each subtask was completed (None: not yet)."""
        return list(self._done_step)

    def success(self) -> bool:
        if self.segment is not None:
            return self._done[self.segment]
        return all(self._done)

    def progress(self) -> float:
        """Task progress TP (FLOMO §4.1): fraction of the ordered subtasks done."""
        return float(sum(self._done)) / max(1, len(self._done))

    def diverged(self) -> str | None:
        d = self.data
        if not np.isfinite(d.qpos).all():
            return "non-finite qpos"
        if not np.isfinite(d.qvel).all():
            return "non-finite qvel"
        vmax = float(np.abs(d.qvel).max(initial=0.0))
        if vmax > MAX_QVEL:
            return f"qvel exploded (max |qvel| = {vmax:.3g})"
        for name, bid in self.handles.objects.items():
            p = d.xpos[bid]
            if not (scene.ROOM_X[0] - 1 < p[0] < scene.ROOM_X[1] + 1 and scene.ROOM_Y[0] - 1 < p[1] < scene.ROOM_Y[1] + 1
                    and -0.5 < p[2] < scene.ROOM_HEIGHT + 1):  # fmt: skip
                return f"object {name!r} left the room (at {np.round(p, 2).tolist()})"
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            return "bad qacc (simulation unstable)"
        return None

    def truncated(self) -> bool:
        return self.steps >= self.max_steps

    # ------------------------------------------------------------------ observations

    def state_vector(self) -> np.ndarray:
        """Robot: ``G1Robot.proprioception_vector`` (35). Human (17): palms in the heading frame (6),
        closure (2), head position in the heading frame (3), head forward axis in the heading frame (3),
        heading velocity (3)."""
        m, d = self.model, self.data
        if not self.is_human:
            return self.embodiment.proprioception_vector(m, d)
        hb = self.embodiment
        x, y, _ = hb.pose
        r = self.heading_rot()
        o = np.array([x, y, 0.0])
        kp = hb.keypoints(m, d)
        palms = (kp.hands - o) @ r
        return np.concatenate([
            palms.ravel(), hb.closure, r.T @ (kp.head_pos - o), r.T @ kp.head_rot[:, 0], hb.heading.velocity,
        ]).astype(np.float32)  # fmt: skip

    def keypoints(self) -> Keypoints:
        return self.embodiment.keypoints(self.model, self.data)

    def observation(self) -> dict:
        """Images per camera (uint8 [H, W, 3]), optional depth / segmentation, state, keypoints."""
        cfg = self.config
        images, depth, seg = {}, {}, {}
        for cam in self.renderer.cameras:
            f = self.renderer.render(
                self.data, cam, rgb=True, depth=cfg.depth, segmentation=cfg.segmentation
            )
            images[cam] = f.rgb
            if cfg.depth:
                depth[cam] = f.depth.astype(np.float32)
            if cfg.segmentation:
                seg[cam] = f.seg
        obs = {"images": images, "state": self.state_vector(), "keypoints": self.keypoints()}
        if cfg.depth:
            obs["depth"] = depth
        if cfg.segmentation:
            obs["segmentation"] = seg
        return obs

    def hand_contacts(self) -> dict[str, int]:
        """Number of active contacts touching each hand (robot); human: objects carried per hand (0/1)."""
        if self.is_human:
            return {s: int(self._carry[s] is not None) for s in SIDES}
        m, d = self.model, self.data
        out = {s: 0 for s in SIDES}
        for c in d.contact[: d.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            for s in SIDES:
                if (b1 in self._hand_bodies[s]) != (b2 in self._hand_bodies[s]):
                    out[s] += 1
        return out

    def privileged(self) -> dict:
        """Simulator ground truth for experts and logging."""
        m, d = self.model, self.data
        ee = [self.ee_pose(s) for s in SIDES]
        out = {
            "objects": {n: scene.object_pose(m, d, n) for n in self.handles.objects},
            "ee_pos": np.stack([e[0] for e in ee]),
            "ee_rot": np.stack([e[1] for e in ee]),
            "base_pose": self.base_pose(),
            "held": self.held(),
            "contacts": self.hand_contacts(),
            "subtask_index": self.subtask_index(),
            "subtasks_done": self.subtasks_done(),
            "progress": self.progress(),
            "params": dict(self.params),
        }
        if self.handles.door_qpos >= 0:
            out["door_angle"] = scene.door_angle(m, d)
        return out

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
