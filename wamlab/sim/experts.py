"""Scripted experts: state machines on privileged state that solve every task.

DESIGN.md, "Simulation" ("Experts"). One plan serves both embodiments. The plan is a
chain of *skills* (Python generators), one or more per subtask: ``move_to`` (walk to a
floor pose: turn towards the goal and walk for long distances, then a holonomic
approach), ``pick`` (align the base beside the object, hand behind / above it, then
onto it, close, lift to a carry pose), ``place`` (walk to the container's stand, hold
the object over the region, release, retract), ``bimanual`` (both hands onto the tote
handles or onto two boxes), ``push`` (hand behind the block, push forward until it is
on the mark) and ``close_door`` (hand on the door's outer face, following the door's
arc while the base follows the hand). Skills set, every control step, a desired palm
point per hand in the body's heading frame (z absolute) or None (rest), a closure per
hand and a floor-pose target for the base.

``Expert.act`` turns that into an action in the world's action mode:

* robot, "joint": the commanded palm point moves towards the desired one at most
  0.5 m/s; damped least-squares IK (``ik.ee_delta_to_joint_targets``, world frame,
  towards the palm orientation of the ready posture) gives the arm joint targets;
  arms without a target go to the ready posture; the locomotion command comes from a
  proportional controller on the heading-frame pose error (clipped to the G1 limits);
* robot, "ee": the same commanded palm points as EE position deltas (no rotation);
* human (``act_human``): the same palm points as IK hand targets, closure and command.

``run_episode`` rolls an expert out. ``reach_subtask`` is the world's default subtask
driver: segment tasks and ``World.set_state_for_subtask`` use it to run the expert
through the earlier subtasks unrecorded (segmented recording, RISE §V-C).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from wamlab.sim import scene
from wamlab.sim.ik import ee_delta_to_joint_targets
from wamlab.sim.rollout import SETTLE_STEPS, ExpertActor, RolloutHooks, WorldStepper, rollout
from wamlab.sim.tasks import REGION_FIXTURE, Subtask, get_task
from wamlab.sim.transforms import rotation_error

SIDES = ("left", "right")
HAND_SPEED = 0.5  # m/s of the commanded palm point
REACH = {
    "robot": 0.36,
    "human": 0.36,
}  # forward distance from the heading origin to a reached point
LATERAL = {"robot": 0.09, "human": 0.14}
CARRY = {"robot": (0.30, 0.11, 1.0), "human": (0.32, 0.16, 1.0)}  # local x, |y|, world z
# palm centres in the G1's ready posture (heading frame, z absolute; measured after G1Robot.reset)
HOME_PALM = {"left": np.array([0.363, 0.088, 0.831]), "right": np.array([0.363, -0.088, 0.831])}
IDLE_OFFSET = np.array(
    [-0.04, 0.0, 0.15]
)  # robot arms with nothing to do: ready pose, raised over the table
MAX_CMD = {"robot": (0.6, 0.3, 1.0), "human": (0.8, 0.4, 1.2)}
# how far past its stand pose (towards the fixture) the base may step to reach an object; the cart's
# top starts 30 cm from its stand pose (tables: 20 cm), so the body can close in further there
MAX_FWD = {"cart": 0.22}
DEFAULT_MAX_FWD = 0.12

DROP_REGIONS = ("trash", "bin_white", "bin_black")
ROUTES: dict[tuple[str, str], list[tuple[float, float, float]]] = {
    # table_a -> table_b goes around table_a's -y end and through the doorway
    ("table_a", "table_b"): [
        (0.35, 0.0, 0.0),
        (0.35, -1.15, 0.0),
        (1.8, -1.15, 0.0),
        (1.8, 0.0, 0.0),
    ],
}


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


@dataclass
class EpisodeResult:
    success: bool
    progress: float
    steps: int
    subtask_done_steps: list[int | None]
    frames: list | None = None
    wall_s: float = 0.0
    error: str | None = None
    seed: int | None = None
    phases: list[str] = field(default_factory=list)


class Expert:
    """Scripted expert for one ``World`` (robot or human); see the module docstring."""

    def __init__(self, world):
        self.kind = "human" if world.is_human else "robot"
        self.reset(world)

    # ------------------------------------------------------------------ state

    def reset(self, world) -> None:
        self.want: dict[str, np.ndarray | None] = {s: None for s in SIDES}
        self.cmd: dict[str, np.ndarray | None] = {s: None for s in SIDES}
        self.closure = np.zeros(2)
        self.base_target: np.ndarray | None = None
        self.face_travel = True
        self.base_speed: float | None = None
        self.hand_speed = HAND_SPEED
        self.phase = "start"
        self.done = False
        self.failed: str | None = None
        self._side_of: dict[str, str] = {}
        if self.kind == "robot":
            rot = world.heading_rot()
            self.home_rot = {
                s: rot.T @ world.ee_pose(s)[1] for s in SIDES
            }  # palm rotation, heading frame
            self.home_local = {s: HOME_PALM[s] + IDLE_OFFSET for s in SIDES}
        held = world.held()
        for i, s in enumerate(SIDES):  # keep holding what is held (segment start states)
            if held[s] is not None:
                self.closure[i] = 1.0
                self.want[s] = self.to_local(world, world.ee_pose(s)[0])
                self._side_of[held[s]] = s
        self._plan = self._run_plan(world)

    # ------------------------------------------------------------------ frames

    @staticmethod
    def to_local(world, p) -> np.ndarray:
        x, y, yaw = world.base_pose()
        xy = _rot2(yaw).T @ (np.asarray(p[:2], float) - [x, y])
        return np.array([xy[0], xy[1], p[2]])

    @staticmethod
    def to_world(world, q) -> np.ndarray:
        x, y, yaw = world.base_pose()
        xy = _rot2(yaw) @ np.asarray(q[:2], float) + [x, y]
        return np.array([xy[0], xy[1], q[2]])

    # ------------------------------------------------------------------ acting

    def _tick(self, world) -> None:
        if self.done:
            return
        try:
            next(self._plan)
        except StopIteration:
            self.done = True
            self.phase = "done"
            self.base_target = None

    def _step_cmd(self, world) -> None:
        step = self.hand_speed * world.control_dt
        for s in SIDES:
            w = self.want[s]
            if w is None:
                self.cmd[s] = None
                continue
            if self.cmd[s] is None:
                self.cmd[s] = self.to_local(world, world.ee_pose(s)[0])
            e = w - self.cmd[s]
            n = np.linalg.norm(e)
            self.cmd[s] = w.copy() if n <= step else self.cmd[s] + e * (step / n)

    def _base_command(self, world) -> np.ndarray:
        if self.base_target is None:
            return np.zeros(3)
        x, y, yaw = world.base_pose()
        tx, ty, tyaw = self.base_target
        e = np.array([tx - x, ty - y])
        dist = float(np.linalg.norm(e))
        el = _rot2(yaw).T @ e
        vmax = np.array(MAX_CMD[self.kind])
        if self.base_speed is not None:
            vmax[:2] = np.minimum(vmax[:2], self.base_speed)
        if self.face_travel and dist > 0.6:
            heading = math.atan2(e[1], e[0])
            yerr = _wrap(heading - yaw)
            vx = 2.0 * el[0] if abs(yerr) < 0.6 else 0.0
            cmd = np.array([vx, 2.0 * el[1] if abs(yerr) < 0.6 else 0.0, 2.5 * yerr])
        else:
            cmd = np.array([2.5 * el[0], 2.5 * el[1], 2.5 * _wrap(tyaw - yaw)])
        return np.clip(cmd, -vmax, vmax)

    def act(self, world) -> np.ndarray:
        """Robot action in ``world.config.action_mode``."""
        self._tick(world)
        self._step_cmd(world)
        robot, m, d = world.embodiment, world.model, world.data
        rot = world.heading_rot()
        loco = self._base_command(world)
        if world.config.action_mode == "joint":
            q = robot.upper_body_targets(d)
            names = robot.upper_body_joint_names
            for s in SIDES:
                idx = [names.index(j) for j in robot.arm_joint_names(s)]
                target = self.cmd[s] if self.cmd[s] is not None else self.home_local[s]
                pos, r_now = world.ee_pose(s)
                goal = self.to_world(world, target)
                drot = rotation_error(rot @ self.home_rot[s], r_now)
                qs = ee_delta_to_joint_targets(
                    robot, m, d, s, goal - pos, drot, frame="world", max_iters=12
                )
                q[idx] = qs[idx]
            q[0] = 0.0
            return np.concatenate([q, self.closure, loco])
        out = np.zeros(17)
        for i, s in enumerate(SIDES):
            target = self.cmd[s] if self.cmd[s] is not None else self.home_local[s]
            pos, _ = world.ee_pose(s)
            delta = rot.T @ (self.to_world(world, target) - pos)
            n = np.linalg.norm(delta)
            out[6 * i : 6 * i + 3] = delta if n < 0.06 else delta * (0.06 / n)
        out[12:14] = self.closure
        out[14:17] = loco
        return out

    def act_human(self, world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Human control: (palm targets [2, 3] with NaN rows at rest, closure [2], command [3])."""
        self._tick(world)
        self._step_cmd(world)
        t = np.full((2, 3), np.nan)
        for i, s in enumerate(SIDES):
            if self.cmd[s] is not None:
                t[i] = self.to_world(world, self.cmd[s])
        return t, self.closure.copy(), self._base_command(world)

    # ------------------------------------------------------------------ skill helpers

    def _err(self, world, side: str) -> float:
        if self.want[side] is None:
            return 0.0
        return float(np.linalg.norm(self.to_world(world, self.want[side]) - world.ee_pose(side)[0]))

    def hold(self, world, n: int) -> Iterator[None]:
        for _ in range(n):
            yield

    def reach(self, world, targets: dict[str, np.ndarray], tol: float = 0.02, timeout: int = 40,
              min_steps: int = 0, local: bool = False) -> Iterator[None]:  # fmt: skip
        """Move palms to world (or local) points; return when within ``tol`` or after ``timeout`` steps."""
        for s, p in targets.items():
            self.want[s] = (
                None if p is None else (np.asarray(p, float) if local else self.to_local(world, p))
            )
        for k in range(timeout):
            yield
            settled = all(
                self.cmd[s] is None or np.allclose(self.cmd[s], self.want[s]) for s in targets
            )
            if k >= min_steps and settled and all(self._err(world, s) < tol for s in targets):
                return

    def move_to(self, world, pose, tol: float = 0.03, yaw_tol: float = 0.05, timeout: int = 400,
                face_travel: bool = True) -> Iterator[None]:  # fmt: skip
        self.base_target = np.asarray(pose, float)
        self.face_travel = face_travel
        for _ in range(timeout):
            x, y, yaw = world.base_pose()
            if math.hypot(pose[0] - x, pose[1] - y) < tol and abs(_wrap(pose[2] - yaw)) < yaw_tol:
                break
            yield
        self.base_target = np.asarray(world.base_pose(), float)

    def follow_route(self, world, waypoints, final, speed: float | None = None, pause: int = 0,
                     centre_obj: str | None = None) -> Iterator[None]:  # fmt: skip
        """Walk through ``waypoints`` to ``final`` (holonomic). With ``centre_obj`` (a carried load), the
        last waypoint and the goal are shifted sideways so the load, not the body, is on the route's line
        (a tote held off-centre would put an elbow into the door frame)."""
        self.base_speed = speed
        final = np.asarray(final, float)
        for k, wp in enumerate(waypoints):
            wp = np.asarray(wp, float)
            tol = 0.04 if pause else 0.08
            yield from self.move_to(world, wp, tol=tol, yaw_tol=0.1, face_travel=False)
            yield from self.hold(world, pause)  # let a carried load catch up
            if centre_obj is not None and k == len(waypoints) - 1:
                off = self.to_local(world, world.object_pos(centre_obj))[1]
                side = np.array([-math.sin(wp[2]), math.cos(wp[2]), 0.0]) * off
                yield from self.move_to(world, wp - side, tol=0.02, yaw_tol=0.05, face_travel=False)
                yield from self.hold(world, pause)
                final = final - side
        yield from self.move_to(world, final, face_travel=False)
        self.base_speed = None

    def carry_pose(self, side: str) -> np.ndarray:
        x, y, z = CARRY[self.kind]
        return np.array([x, y if side == "left" else -y, z])

    def approach_base(
        self, world, point, fixture: str, lateral: float, reach: float | None = None
    ) -> np.ndarray:
        """Base pose at ``fixture``'s stand (its yaw) from which ``point`` is ``reach`` ahead, ``lateral`` left."""
        sx, sy, syaw = scene.STAND_POSES[fixture]
        r = _rot2(syaw)
        local = r.T @ (np.asarray(point[:2], float) - [sx, sy])
        reach = REACH[self.kind] if reach is None else reach
        fwd = float(np.clip(local[0] - reach, -0.3, MAX_FWD.get(fixture, DEFAULT_MAX_FWD)))
        xy = np.array([sx, sy]) + r @ [fwd, local[1] - lateral]
        return np.array([xy[0], xy[1], syaw])

    def _fixture_of(self, world, obj: str) -> str:
        p = world.object_pos(obj)
        best, best_d = "table_a", np.inf
        for name, (fixture, *_rest) in scene.SUPPORTS.items():
            if fixture not in world.handles.fixtures:
                continue
            c = scene.support_point(name, 0.0, 0.0)
            hx, hy = scene.SUPPORTS[name][4:]
            d = max(abs(p[0] - c[0]) - hx, abs(p[1] - c[1]) - hy, 0.0) + abs(p[2] - c[2]) * 0.1
            if d < best_d:
                best, best_d = fixture, d
        return best

    # ------------------------------------------------------------------ skills

    def pick(
        self, world, obj: str, side: str | None = None, fixture: str | None = None
    ) -> Iterator[None]:
        fixture = fixture or self._fixture_of(world, obj)
        p = world.object_pos(obj)
        if side is None:
            sx, sy, syaw = scene.STAND_POSES[fixture]
            local = _rot2(syaw).T @ (p[:2] - [sx, sy])
            side = "left" if local[1] >= 0 else "right"
        self._side_of[obj] = side
        lat = LATERAL[self.kind] * (1 if side == "left" else -1)
        self.phase = f"approach {obj}"
        yield from self.move_to(
            world, self.approach_base(world, p, fixture, lat, reach=REACH[self.kind] + 0.03)
        )
        for _attempt in range(3):
            p = world.object_pos(obj)
            yaw = world.base_pose()[2]
            fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            self.phase = f"pregrasp {obj}"
            self.closure[SIDES.index(side)] = 0.0
            tall = (
                scene.OBJECT_HALF_HEIGHT.get(obj, 0.04) > 0.06
            )  # bottles: come in level from behind
            pre = p - 0.10 * fwd if tall else p - 0.07 * fwd + [0, 0, 0.07]
            yield from self.reach(world, {side: pre}, tol=0.03, timeout=40)
            self.phase = f"grasp {obj}"
            yield from self.reach(
                world, {side: p - 0.01 * fwd + [0, 0, 0.01]}, tol=0.015, timeout=30
            )
            self.closure[SIDES.index(side)] = 1.0
            for _ in range(10):
                yield
                if world.held()[side] == obj:
                    break
            if world.held()[side] == obj:
                break
            self.closure[SIDES.index(side)] = 0.0
            yield from self.reach(
                world, {side: p - 0.10 * fwd + [0, 0, 0.08]}, tol=0.04, timeout=20
            )
        self.phase = f"lift {obj}"
        yield from self.reach(
            world, {side: world.object_pos(obj) + [0, 0, 0.12]}, tol=0.03, timeout=25
        )
        yield from self.reach(
            world, {side: self.carry_pose(side)}, tol=0.03, timeout=25, local=True
        )

    def place(
        self, world, obj: str, region: str, release_dz: float | None = None
    ) -> Iterator[None]:
        held = world.held()
        side = next((s for s in SIDES if held[s] == obj), self._side_of.get(obj, "right"))
        fixture = REGION_FIXTURE.get(region, "table_a")
        centre, half, _ = world.region_centre(region)
        lat = LATERAL[self.kind] * (1 if side == "left" else -1)
        self.phase = f"to {region}"
        yield from self.move_to(world, self.approach_base(world, centre, fixture, lat))
        top = centre[2] + half[2]
        if release_dz is None:  # deep floor-standing containers: drop from higher up
            release_dz = scene.OBJECT_HALF_HEIGHT.get(obj, 0.05) + (
                0.12 if region in DROP_REGIONS else 0.04
            )
        z = top + release_dz
        self.phase = f"over {region}"
        # targets are for the object's centre: correct by where the object sits in the hand
        held_now = world.held()[side] == obj
        off = world.object_pos(obj) - world.ee_pose(side)[0] if held_now else np.zeros(3)
        off[2] = 0.0
        above = np.array([centre[0], centre[1], max(z, top + 0.14)]) - off
        yield from self.reach(world, {side: above}, tol=0.02, timeout=40)
        if held_now:
            off = world.object_pos(obj) - world.ee_pose(side)[0]
            off[2] = 0.0
        yield from self.reach(
            world, {side: np.array([centre[0], centre[1], z]) - off}, tol=0.015, timeout=30
        )
        self.phase = f"release {obj}"
        self.closure[SIDES.index(side)] = 0.0
        yield from self.hold(world, 8)
        p = world.ee_pose(side)[0]
        yield from self.reach(world, {side: p + [0, 0, 0.10]}, tol=0.03, timeout=15)
        yaw = world.base_pose()[2]
        back = -0.08 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
        yield from self.reach(world, {side: p + back + [0, 0, 0.12]}, tol=0.03, timeout=15)
        self.want[side] = None
        yield from self.hold(world, 6)

    def bimanual_tote(self, world, obj: str = "tote") -> Iterator[None]:
        p = world.object_pos(obj)
        self.phase = f"approach {obj}"
        yield from self.move_to(
            world, self.approach_base(world, p, self._fixture_of(world, obj), 0.0, reach=0.34)
        )
        r = world.heading_rot()
        m, d = world.model, world.data
        handles = {s: d.site_xpos[m.site(f"grasp/tote_{s}").id].copy() for s in SIDES}
        out = {s: r[:, 1] * (0.07 if s == "left" else -0.07) for s in SIDES}
        self.phase = f"pregrasp {obj}"
        yield from self.reach(
            world, {s: handles[s] + out[s] + [0, 0, 0.04] for s in SIDES}, tol=0.03, timeout=50
        )
        self.phase = f"grasp {obj}"
        yield from self.reach(
            world, {s: handles[s] + 0.2 * out[s] for s in SIDES}, tol=0.015, timeout=35
        )
        self.closure[:] = 1.0
        yield from self.hold(world, 8)
        self.phase = f"lift {obj}"
        lift = {s: self.to_local(world, handles[s] + 0.2 * out[s] + [0, 0, 0.14]) for s in SIDES}
        yield from self.reach(world, lift, tol=0.03, timeout=30, local=True)
        carry = {s: lift[s] + [-0.06, 0, 0.0] for s in SIDES}
        yield from self.reach(world, carry, tol=0.03, timeout=20, local=True)

    def place_tote(self, world, obj: str, region: str) -> Iterator[None]:
        centre, half, _ = world.region_centre(region)
        self.phase = f"over {region}"
        x, y, yaw = world.base_pose()
        yield from self.move_to(
            world, (x + 0.18 * math.cos(yaw), y + 0.18 * math.sin(yaw), yaw), face_travel=False
        )
        lowered = {}
        tote_z = world.object_pos(obj)[2]
        for s in SIDES:
            w = self.want[s]
            lowered[s] = w + [0.05, 0, (centre[2] - half[2] + 0.09 + 0.01) - tote_z]
        yield from self.reach(world, lowered, tol=0.02, timeout=40, local=True)
        self.phase = f"release {obj}"
        self.closure[:] = 0.0
        yield from self.hold(world, 8)
        out = {}
        r = world.heading_rot()
        for s in SIDES:
            p = world.ee_pose(s)[0]
            out[s] = p + r[:, 1] * (0.10 if s == "left" else -0.10) + [0, 0, 0.02]
        yield from self.reach(world, out, tol=0.03, timeout=15)
        x, y, yaw = world.base_pose()
        yield from self.move_to(
            world,
            (x - 0.25 * math.cos(yaw), y - 0.25 * math.sin(yaw), yaw),
            face_travel=False,
            timeout=40,
        )
        self.want = {s: None for s in SIDES}
        yield from self.hold(world, 6)

    def bimanual_pick(self, world, objs) -> Iterator[None]:
        pos = {o: world.object_pos(o) for o in objs}
        fixture = self._fixture_of(world, objs[0])
        sx, sy, syaw = scene.STAND_POSES[fixture]
        local = {o: (_rot2(syaw).T @ (pos[o][:2] - [sx, sy])) for o in objs}
        left = max(objs, key=lambda o: local[o][1])
        right = next(o for o in objs if o != left)
        side_obj = {"left": left, "right": right}
        for s, o in side_obj.items():
            self._side_of[o] = s
        mid = 0.5 * (pos[left] + pos[right])
        self.phase = "approach boxes"
        yield from self.move_to(world, self.approach_base(world, mid, fixture, 0.0))
        yaw = world.base_pose()[2]
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        for _attempt in range(3):
            pos = {o: world.object_pos(o) for o in objs}
            todo = [s for s in SIDES if world.held()[s] != side_obj[s]]
            if not todo:
                break
            self.phase = "pregrasp boxes"
            for s in todo:
                self.closure[SIDES.index(s)] = 0.0
            yield from self.reach(
                world,
                {s: pos[side_obj[s]] - 0.10 * fwd + [0, 0, 0.06] for s in todo},
                tol=0.03,
                timeout=40,
            )
            self.phase = "grasp boxes"
            yield from self.reach(
                world,
                {s: pos[side_obj[s]] - 0.02 * fwd + [0, 0, 0.01] for s in todo},
                tol=0.015,
                timeout=30,
            )
            for s in todo:
                self.closure[SIDES.index(s)] = 1.0
            yield from self.hold(world, 8)
        self.phase = "lift boxes"
        yield from self.reach(
            world,
            {s: world.object_pos(side_obj[s]) + [0, 0, 0.12] for s in SIDES},
            tol=0.03,
            timeout=25,
        )
        yield from self.reach(
            world, {s: self.carry_pose(s) for s in SIDES}, tol=0.03, timeout=25, local=True
        )

    def push(self, world, obj: str, region: str) -> Iterator[None]:
        """Hand fixed ahead of the body at the block's height; the body walks forward to push."""
        centre, _, _ = world.region_centre(region)
        p = world.object_pos(obj)
        side = "right" if self.to_local(world, p)[1] < 0 else "left"
        lat = LATERAL[self.kind] * (1 if side == "left" else -1)
        hand_x, gap = REACH[self.kind] - 0.02, 0.14
        self.phase = f"approach {obj}"
        yield from self.move_to(
            world, self.approach_base(world, p, "table_a", lat, reach=hand_x + gap)
        )
        yaw = world.base_pose()[2]
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        i = SIDES.index(side)
        self.closure[i] = 0.4  # curled fingers, below the grasp threshold
        z = p[2] + 0.01
        hand_local = np.array([hand_x, lat, z])
        self.phase = f"prepush {obj}"
        yield from self.reach(
            world, {side: hand_local + [0, 0, 0.08]}, tol=0.03, timeout=40, local=True
        )
        hand_local[1] = self.to_local(world, world.object_pos(obj))[
            1
        ]  # push through the block's centre line
        yield from self.reach(world, {side: hand_local}, tol=0.015, timeout=30, local=True)
        self.phase = f"contact {obj}"
        self.base_speed = 0.08
        self.face_travel = False
        p0 = world.object_pos(obj)
        for _ in range(80):
            p = world.object_pos(obj)
            if (p - p0) @ fwd > 0.002:  # touching: the block has started to move
                break
            x, y, _ = world.base_pose()
            self.base_target = np.array([x + 0.05 * fwd[0], y + 0.05 * fwd[1], yaw])
            yield
        self.phase = f"push {obj}"
        for _ in range(80):
            p = world.object_pos(obj)
            remaining = float((centre - p) @ fwd)
            if remaining < 0.003:
                break
            x, y, _ = world.base_pose()
            self.base_target = np.array(
                [x + (remaining + 0.004) * fwd[0], y + (remaining + 0.004) * fwd[1], yaw]
            )
            yield
        x, y, _ = world.base_pose()
        self.base_target = np.array([x, y, yaw])
        self.phase = f"retract {obj}"
        yield from self.reach(
            world, {side: hand_local + [-0.03, 0, 0.09]}, tol=0.03, timeout=15, local=True
        )
        self.base_speed = None
        yield from self.move_to(
            world, (x - 0.12 * fwd[0], y - 0.12 * fwd[1], yaw), face_travel=False, timeout=40
        )
        self.want[side] = None
        yield from self.hold(world, 6)

    def close_door(self, world) -> Iterator[None]:
        m, d = world.model, world.data
        hinge = d.xpos[m.body("cabinet/door").id].copy()
        r_push, z, side = 0.42, 0.56, "right"
        lat = -LATERAL[self.kind]

        def face_point(theta, off):
            u = np.array([-math.sin(theta), math.cos(theta), 0.0])
            n_out = np.array([-math.cos(theta), -math.sin(theta), 0.0])
            p = hinge + r_push * u + (0.012 + off) * n_out
            p[2] = z
            return p

        def base_for(theta, hand):
            dvec = np.array([math.cos(theta), math.sin(theta)])
            uvec = np.array([-math.sin(theta), math.cos(theta)])
            xy = hand[:2] - (REACH[self.kind] + 0.04) * dvec - lat * uvec
            return np.array([xy[0], xy[1], theta])

        theta = scene.door_angle(m, d)
        self.phase = "approach door"
        yield from self.move_to(world, base_for(theta, face_point(theta, 0.10)), face_travel=False)
        self.closure[SIDES.index(side)] = 0.4
        yield from self.reach(
            world, {side: face_point(theta, 0.12) + [0, 0, 0.08]}, tol=0.03, timeout=40
        )
        yield from self.reach(world, {side: face_point(theta, 0.06)}, tol=0.02, timeout=30)
        self.phase = "push door"
        self.hand_speed = 0.35
        self.face_travel = False
        for _ in range(250):
            theta = scene.door_angle(m, d)
            if theta < math.radians(2.0):
                break
            goal = max(theta - 0.18, -0.1)
            tgt = face_point(goal, 0.0)
            self.want[side] = self.to_local(world, tgt)
            self.base_target = base_for(max(theta - 0.1, 0.0), tgt)
            yield
        self.hand_speed = HAND_SPEED
        self.base_target = np.asarray(world.base_pose(), float)
        self.phase = "retract"
        hand = world.ee_pose(side)[0]
        yaw = world.base_pose()[2]
        yield from self.reach(world, {side: hand - 0.10 * np.array([math.cos(yaw), math.sin(yaw), 0]) + [0, 0, 0.05]},
                              tol=0.03, timeout=20)  # fmt: skip
        self.want[side] = None
        yield from self.hold(world, 5)

    # ------------------------------------------------------------------ plan

    def _run_plan(self, world) -> Iterator[None]:
        subs: list[Subtask] = world.subtasks
        start = world.subtask_index()
        held = world.held()
        carrying_tote = held["left"] is not None and held["left"] == held["right"]  # segment starts
        for k in range(start, len(subs)):
            st = subs[k]
            if st.kind == "move":
                fixture = st.target[len("stand_") :]
                self.phase = f"move to {fixture}"
                for s in SIDES:  # carry pose for held objects, rest otherwise
                    if world.held()[s] is not None and not carrying_tote:
                        self.want[s] = self.carry_pose(s)
                here = self._nearest_stand(world)
                route = ROUTES.get((here, fixture))
                final = np.array(scene.STAND_POSES[fixture])
                if route:
                    yield from self.follow_route(
                        world, route, final, speed=0.3 if carrying_tote else None,
                        pause=12 if carrying_tote else 0, centre_obj=st.object if carrying_tote else None,
                    )  # fmt: skip
                else:  # stop 10 cm short of the stand pose (inside its region): the idle hands stay clear
                    back = 0.10 * np.array([math.cos(final[2]), math.sin(final[2]), 0.0])
                    yield from self.move_to(world, final - back)
            elif st.kind == "pick":
                yield from self.pick(world, st.object)
            elif st.kind == "place":
                if carrying_tote:
                    yield from self.place_tote(world, st.object, st.target)
                    carrying_tote = False
                else:
                    yield from self.place(world, st.object, st.target)
            elif st.kind == "bimanual_grasp":
                if len(st.objects) == 1:
                    yield from self.bimanual_tote(world, st.object)
                    carrying_tote = True
                else:
                    yield from self.bimanual_pick(world, st.objects)
            elif st.kind == "transfer":
                fixture = self._fixture_of(world, st.object)
                self.phase = f"move to {fixture}"
                yield from self.move_to(world, np.array(scene.STAND_POSES[fixture]))
                yield from self.pick(world, st.object, fixture=fixture)
                yield from self.place(world, st.object, st.target)
            elif st.kind == "push":
                yield from self.push(world, st.object, st.target)
            elif st.kind == "close_door":
                yield from self.close_door(world)
            # give the check a few steps to latch
            for _ in range(10):
                if world.subtasks_done()[k]:
                    break
                yield

    def _nearest_stand(self, world) -> str:
        x, y, _ = world.base_pose()
        return min(
            scene.STAND_POSES,
            key=lambda f: math.hypot(scene.STAND_POSES[f][0] - x, scene.STAND_POSES[f][1] - y),
        )


def make_expert(world) -> Expert:
    """The scripted expert for ``world``'s task and embodiment."""
    return Expert(world)


def expert_step(world, expert: Expert) -> None:
    """One control step of ``world`` driven by ``expert`` (robot action or human hand targets)."""
    if world.is_human:
        world.apply_human(*expert.act_human(world))
    else:
        world.apply_action(expert.act(world))


def reach_subtask(world, k: int) -> None:
    """Run a fresh scripted expert from ``world``'s reset state until subtask ``k`` is active.

    The world's default subtask driver (``World(config, subtask_driver=...)``). Raises
    RuntimeError when the expert does not get there within the (parent) task's step limit.
    """
    expert = make_expert(world)
    expert.reset(world)
    task = world.task
    limit = (get_task(task.segment_of) if task.segment_of else task).max_steps
    while world.subtask_index() < k:
        if world.steps >= limit or expert.done:
            raise RuntimeError(
                f"set_state_for_subtask: the expert did not reach subtask {k} of {task.segment_of!r} "
                f"(seed {world.seed}, stuck in phase {expert.phase!r})"
            )
        expert_step(world, expert)


class _EpisodeHooks(RolloutHooks):
    """What :func:`run_episode` records: the expert's phases, ``on_step`` and the frames,
    for every step before the expert's plan is over and the step that ends it (not the
    settle steps after it, where divergence is not checked either)."""

    def __init__(self, expert: Expert, on_step: Callable | None, frames: list | None) -> None:
        self.expert, self.on_step_fn, self.frames = expert, on_step, frames
        self.phases: list[str] = []
        self.settling = False

    def on_step(self, env, obs, info, action) -> None:
        if self.settling:
            return
        world = env.world
        if not self.phases or self.phases[-1] != self.expert.phase:
            self.phases.append(self.expert.phase)
        if self.on_step_fn is not None:
            self.on_step_fn(world, action)
        if self.frames is not None:
            self.frames.append(world.observation())
        if self.expert.done:  # let objects settle for a moment after the last skill
            self.settling = True
            env.check_divergence = False


def run_episode(world, expert: Expert | None = None, seed: int | None = None, max_steps: int | None = None,
                on_step: Callable | None = None, record_frames: bool = False, segment: int | None = None) -> EpisodeResult:  # fmt: skip
    """Reset ``world`` with ``seed`` (or ``set_state_for_subtask(segment, seed)``), run the expert until
    success, the expert finishes (then ``SETTLE_STEPS`` more steps), divergence or ``max_steps``
    (:func:`wamlab.sim.rollout.rollout`). ``on_step(world, action_or_human_tuple)`` is called after
    every step; ``record_frames`` keeps ``world.observation()`` per step."""
    t0 = time.perf_counter()
    if segment is None:
        world.reset(seed)
    else:
        world.set_state_for_subtask(segment, seed)
    expert = expert or make_expert(world)
    expert.reset(world)
    limit = max_steps or world.max_steps
    hooks = _EpisodeHooks(expert, on_step, [] if record_frames else None)
    error = None
    if world.steps < limit and not world.success():
        error = rollout(WorldStepper(world, limit), ExpertActor(expert), (hooks,), settle_steps=SETTLE_STEPS).error
    return EpisodeResult(
        success=bool(world.success()), progress=world.progress(), steps=world.steps,
        subtask_done_steps=world.subtask_done_steps(), frames=hooks.frames, wall_s=time.perf_counter() - t0,
        error=error, seed=seed, phases=hooks.phases,
    )  # fmt: skip
