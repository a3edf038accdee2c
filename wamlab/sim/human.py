"""A kinematic human body: dm_control's CMU humanoid performing the tasks (DESIGN.md, "Simulation").

Being-M0.7 and FLOMO pretrain on *human* video + motion that has no robot actions.
``HumanBody`` produces that data in our own world: the same tasks, done by a
human-proportioned body (about 1.6 m standing, shoulders about 1.4 m, arms about
0.6 m) rather than the 1.3 m G1 -- a real morphology gap.

The model is ``dm_control/suite/humanoid_CMU.xml`` from the installed dm-control
wheel, read as an ``MjSpec``. Its floor, light, cameras, touch sites, actuators and
sensors are dropped, its free joint is replaced by a mocap body, and every name gets
the prefix ``human/``. Sizes are kept as they are.

Kinematic, never dynamic:

* the pelvis is a mocap body placed each update from a ``HeadingIntegrator`` (the
  locomotion command) plus a small gait bob; the feet follow a ``GaitGenerator``
  (both from ``wamlab.sim.wbc``), so foot positions are real and alternate;
* legs (feet on the gait's footholds, soles flat), arms (palms on hand targets, palm
  normals soft-aligned), spine and neck (gaze) are solved together by one damped
  least-squares whole-body IK (a task hierarchy with posture in the null space);
* all joint angles are written into ``qpos`` directly, ``qvel`` is zeroed, and
  ``mj_forward`` is called. The human's geoms have ``contype = conaffinity = 0``
  (it never pushes objects) and its bodies ``gravcomp = 1`` with no joint springs, so
  ``mj_step`` on the shared world leaves its pose exactly where it was put;
* there are no actuators and no robot actions; closing a hand only curls the fingers
  (visual);
* grasping is kinematic too: ``attach_object`` freezes the object's pose relative to
  the palm, and every later update writes the object's free joint from the palm's
  pose (velocity zeroed, gravity compensated while held). ``release_object`` hands it
  back to physics, where it falls.

Keypoints follow the robot's definitions: ``human/head`` is the point between the
eyes on the face (x forward, y left, z up; the head camera ``human/head_cam`` sits
there and looks along x), ``human/{left,right}_palm`` the palm centres and
``human/{left,right}_sole`` the middle of the soles (between heel and toe contact
points, z = 0 when standing on the floor).
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from wamlab.sim.embodiment import EMBODIMENT_HUMAN, Embodiment, Keypoints
from wamlab.sim.transforms import camera_quat, mat_to_quat, rotation_error, yaw_mat, yaw_quat
from wamlab.sim.wbc import GaitGenerator, GaitParams, GaitState, HeadingIntegrator

PREFIX = "human/"
SIDES = ("left", "right")

# CMU joint names (without prefix), grouped by what drives them.
LEG_JOINTS = {
    s: tuple(f"{s[0]}{j}" for j in ("femurrz", "femurry", "femurrx", "tibiarx", "footrz", "footrx"))
    for s in SIDES
}
SPINE_JOINTS = tuple(
    f"{b}{a}" for b in ("lowerback", "upperback", "thorax") for a in ("rz", "ry", "rx")
)
NECK_JOINTS = tuple(
    f"{b}{a}" for b in ("lowerneck", "upperneck", "head") for a in ("rz", "ry", "rx")
)
ARM_JOINTS = {
    s: tuple(
        f"{s[0]}{j}"
        for j in (
            "claviclerz",
            "claviclery",
            "humerusrz",
            "humerusry",
            "humerusrx",
            "radiusrx",
            "wristry",
            "handrz",
            "handrx",
        )
    )
    for s in SIDES
}
FINGER_JOINTS = {s: tuple(f"{s[0]}{j}" for j in ("fingersrx", "thumbrz", "thumbrx")) for s in SIDES}
FINGER_CLOSED = np.array([1.35, 0.35, 0.9])  # finger / thumb angles (rad) at closure 1

# Frame change from the CMU model (x left, y up, z forward) to ours (x forward, y left, z up):
# columns are the images of the CMU axes.
CMU_TO_WORLD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def cmu_xml_path() -> Path:
    """Path of ``humanoid_CMU.xml`` inside the installed dm-control wheel (not imported)."""
    spec = importlib.util.find_spec("dm_control")
    if spec is None or spec.origin is None:
        raise ImportError(
            "dm-control is not installed; HumanBody needs its humanoid_CMU.xml (pip install dm-control)"
        )
    path = Path(spec.origin).parent / "suite" / "humanoid_CMU.xml"
    if not path.exists():
        raise FileNotFoundError(f"dm-control is installed but {path} is missing")
    return path


@dataclass
class HumanParams:
    """Gait, IK and posture settings of the human (metres, seconds, radians)."""

    foot_half_width: float = 0.10  # nominal feet at y = +-this in the heading frame
    foot_forward: float = 0.03  # nominal feet slightly ahead of the heading origin
    pelvis_back: float = 0.02  # pelvis origin this far behind the heading origin
    knee_bend: float = 0.975  # standing hip-sole distance as a fraction of the straight leg
    bob: float = 0.012  # pelvis rise at mid stance while walking
    step_length: float = 0.30
    step_height: float = 0.07
    max_vx: float = 1.0
    max_vy: float = 0.4
    max_yaw_rate: float = 1.5
    step_iters: int = 4  # IK iterations per locomote call (warm-started)
    solve_iters: int = 60  # IK iterations for set_hand_targets / reset
    tol: float = 1e-3  # IK stops when task errors are below this (m; 10x for the soft tasks)
    damping: float = 0.02
    palm_weight: float = 0.3  # soft palm-normal alignment
    gaze_weight: float = 0.5
    gaze_distance: float = 2.0  # default gaze point: this far ahead ...
    gaze_height: float = 0.8  # ... at this height (a glance at the floor/tables ahead)


class HumanBody(Embodiment):
    """The CMU humanoid as a kinematic ``Embodiment`` (see the module docstring)."""

    name = EMBODIMENT_HUMAN
    prefix = PREFIX

    def __init__(self, params: HumanParams | None = None):
        self.p = params or HumanParams()
        self.heading = HeadingIntegrator(self.p.max_vx, self.p.max_vy, self.p.max_yaw_rate)
        self.gait = GaitGenerator(
            GaitParams(
                foot_offsets=np.array(
                    [
                        [self.p.foot_forward, self.p.foot_half_width],
                        [self.p.foot_forward, -self.p.foot_half_width],
                    ]
                ),
                step_length=self.p.step_length,
                step_height=self.p.step_height,
            )
        )
        self.gait_state: GaitState = self.gait.state()
        self.hand_targets = np.full((2, 3), np.nan)
        self.palm_normals = np.full((2, 3), np.nan)
        self.gaze_target: np.ndarray | None = None
        self.closure = np.zeros(2)
        self.graspables: list[str] | None = None
        self.held: str | None = None
        self._bound = False

    # ------------------------------------------------------------------ building

    def attach(self, world: mujoco.MjSpec, pos: np.ndarray, yaw: float) -> None:
        """Add the stripped CMU body under a mocap pelvis ``human/mocap`` to ``world``."""
        cmu = mujoco.MjSpec.from_file(str(cmu_xml_path()))
        for el in [*cmu.actuators, *cmu.sensors, *cmu.lights, *cmu.cameras, *cmu.worldbody.geoms]:
            cmu.delete(el)
        for site in list(cmu.sites):
            cmu.delete(site)
        root = cmu.body("root")
        for j in list(root.joints):  # the free joint: the mocap pelvis replaces it
            cmu.delete(j)
        root.pos, root.quat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
        root.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT  # drop euler="90 0 0"

        # Appearance: skin, clothes, shoes (the suite's materials are dropped).
        for m in list(cmu.materials):
            cmu.delete(m)
        for t in list(cmu.textures):
            cmu.delete(t)
        cmu.add_material(name="skin", rgba=[0.80, 0.62, 0.50, 1])
        cmu.add_material(name="shirt", rgba=[0.25, 0.45, 0.70, 1])
        cmu.add_material(name="trousers", rgba=[0.20, 0.22, 0.28, 1])
        cmu.add_material(name="shoes", rgba=[0.12, 0.10, 0.10, 1])
        cmu.add_material(name="eyes", rgba=[0.10, 0.10, 0.12, 1])
        for default in _all_defaults(cmu):
            default.geom.material = ""
        for g in cmu.geoms:
            g.material = _material_of(g.name)
            g.contype, g.conaffinity = 0, 0
        for body in cmu.bodies:
            body.gravcomp = 1.0
        for j in cmu.joints:
            j.stiffness, j.damping, j.armature = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.01

        sole = _measure_soles(cmu)
        for side in SIDES:
            foot = cmu.body(f"{side[0]}foot")
            foot.add_site(
                name=f"{side}_sole",
                pos=list(sole[side][0]),
                quat=list(sole[side][1]),
                size=[0.01, 0, 0],
                group=4,
            )
            hand = cmu.body(f"{side[0]}hand")
            # palm frame: x along the fingers (-y of the hand), z out of the palm (-z), y = z x x
            palm_rot = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
            hand.add_site(
                name=f"{side}_palm",
                pos=[0.0, -0.05, -0.02],
                quat=list(mat_to_quat(palm_rot)),
                size=[0.01, 0, 0],
                group=4,
            )
            # wrist camera above the back of the hand, looking along the fingers and down to the palm side
            cam_pos = np.array([0.0, 0.08, 0.08])
            cam_quat = camera_quat(
                forward=np.array([0.0, -1.0, -0.45]), up=np.array([0.0, 0.0, 1.0])
            )
            hand.add_camera(
                name=f"wrist_{side}_cam", pos=list(cam_pos), quat=list(cam_quat), fovy=75
            )
        head = cmu.body("head")
        # CMU head frame: x left, y up, z forward. The face surface between the eyes:
        head_rot = CMU_TO_WORLD.T  # site x = head z (forward), y = head x (left), z = head y (up)
        head.add_site(
            name="head",
            pos=[0.0, 0.11, 0.13],
            quat=list(mat_to_quat(head_rot)),
            size=[0.01, 0, 0],
            group=4,
        )
        head.add_camera(
            name="head_cam",
            pos=[0.0, 0.11, 0.13],
            quat=list(
                camera_quat(forward=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0, 0.0]))
            ),
            fovy=80,
        )

        cmu.visual.map.znear = world.visual.map.znear  # avoid an attach conflict warning
        pos = np.asarray(pos, float)
        mocap = world.worldbody.add_body(
            name=f"{PREFIX}mocap",
            mocap=True,
            pos=[float(pos[0]), float(pos[1]), 0.9],
            quat=list(yaw_quat(yaw)),
        )
        frame = mocap.add_frame(quat=list(mat_to_quat(CMU_TO_WORLD)))
        frame.attach_body(root, PREFIX, "")

    def register_graspables(self, spec: mujoco.MjSpec, body_names: Sequence[str]) -> None:
        """Remember which bodies ``attach_object`` may carry (scene objects and distractors)."""
        self.graspables = list(body_names)

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Resolve ids; derive the standing height and the rest posture."""

        def jid(name: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, PREFIX + name)
            if i < 0:
                raise KeyError(
                    f"HumanBody.bind: joint {PREFIX + name!r} not in the model (was attach() called?)"
                )
            return i

        def sid(name: str) -> int:
            i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, PREFIX + name)
            if i < 0:
                raise KeyError(f"HumanBody.bind: site {PREFIX + name!r} not in the model")
            return i

        groups = {
            "leg_left": LEG_JOINTS["left"],
            "leg_right": LEG_JOINTS["right"],
            "spine": SPINE_JOINTS,
            "neck": NECK_JOINTS,
            "arm_left": ARM_JOINTS["left"],
            "arm_right": ARM_JOINTS["right"],
        }
        names = [n for g in groups.values() for n in g]
        jids = np.array([jid(n) for n in names])
        self._qadr = model.jnt_qposadr[jids].astype(int)
        self._dof = model.jnt_dofadr[jids].astype(int)
        self._lo = model.jnt_range[jids, 0] + 1e-3
        self._hi = model.jnt_range[jids, 1] - 1e-3
        self._slices, k = {}, 0
        for g, js in groups.items():
            self._slices[g] = slice(k, k + len(js))
            k += len(js)
        self._finger_qadr = {
            s: model.jnt_qposadr[[jid(n) for n in FINGER_JOINTS[s]]].astype(int) for s in SIDES
        }
        self._toe_qadr = model.jnt_qposadr[[jid("ltoesrx"), jid("rtoesrx")]].astype(int)
        all_human = [j for j in range(model.njnt) if model.joint(j).name.startswith(PREFIX)]
        self._all_qadr = model.jnt_qposadr[all_human].astype(int)
        self._all_dof = model.jnt_dofadr[all_human].astype(int)
        self._sole = [sid(f"{s}_sole") for s in SIDES]
        self._palm = [sid(f"{s}_palm") for s in SIDES]
        self._head = sid("head")
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{PREFIX}mocap")
        if body < 0 or model.body_mocapid[body] < 0:
            raise KeyError(f"HumanBody.bind: mocap body {PREFIX}mocap not in the model")
        self._mocap = int(model.body_mocapid[body])
        self._bound = True

        # Standing height and rest posture, solved once on a scratch copy.
        scratch = mujoco.MjData(model)
        scratch.qpos[:] = data.qpos
        scratch.mocap_pos[:], scratch.mocap_quat[:] = data.mocap_pos, data.mocap_quat
        scratch.mocap_pos[self._mocap] = [0.0, 0.0, 1.0]
        scratch.mocap_quat[self._mocap] = [1.0, 0.0, 0.0, 0.0]
        scratch.qpos[self._all_qadr] = 0.0
        mujoco.mj_kinematics(model, scratch)
        hip = scratch.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{PREFIX}lfemur")]
        straight = np.linalg.norm(hip - scratch.site_xpos[self._sole[0]])
        lateral = abs(hip[1]) - self.p.foot_half_width
        hip_below_root = 1.0 - hip[2]
        self.pelvis_height = float(
            hip_below_root + math.sqrt((self.p.knee_bend * straight) ** 2 - lateral**2)
        )
        self._q_rest = np.zeros(len(names))
        # a natural arm rest (hands beside the thighs) found by IK from a mild pose
        self._q = np.zeros(len(names))
        for s, sign in zip(SIDES, (1.0, -1.0)):  # seeds: bent knees, arms lowered from the T-pose
            self._q[self._slices[f"leg_{s}"].start + 3] = 0.3
            self._q[self._slices[f"arm_{s}"].start + 2] = 1.4 * sign
        self._place(model, scratch, np.zeros(3), 0.0, self.gait.reset(np.zeros(3)))
        mujoco.mj_kinematics(model, scratch)
        for i, s in enumerate(SIDES):  # palms hang beside the thighs, elbows slightly bent
            y = 1.0 if s == "left" else -1.0
            shoulder = scratch.xpos[
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{PREFIX}{s[0]}humerus")
            ]
            self.hand_targets[i] = shoulder + [0.06, 0.04 * y, -0.53]
            self.palm_normals[i] = [0.0, -y, 0.0]
        self.gaze_target = None
        self._solve(model, scratch, iters=150, rest_gain=0.0)
        self._q_rest = self._q.copy()
        self._q_rest[self._slices["spine"]] = 0.0
        self._q_rest[self._slices["neck"]] = 0.0
        self.hand_targets[:] = np.nan
        self.palm_normals[:] = np.nan

    def _check_bound(self) -> None:
        if not self._bound:
            raise RuntimeError(
                "HumanBody: call bind(model, data) after compiling the world (compile_world does)"
            )

    # ------------------------------------------------------------------ control

    def reset(
        self, model: mujoco.MjModel, data: mujoco.MjData, pos: np.ndarray, yaw: float
    ) -> None:
        """Stand at ``pos`` (x, y) facing ``yaw``: feet together, arms at rest, hands open, nothing held."""
        self._check_bound()
        if self.held is not None:
            self.release_object(model, data)
        pos = np.asarray(pos, float)
        self.heading.reset(float(pos[0]), float(pos[1]), float(yaw))
        self.gait_state = self.gait.reset(self.heading.pose)
        self.hand_targets[:] = np.nan
        self.palm_normals[:] = np.nan
        self.gaze_target = None
        self.closure[:] = 0.0
        self._q = self._q_rest.copy()
        self._update(model, data, self.p.solve_iters)

    def locomote(
        self, model: mujoco.MjModel, data: mujoco.MjData, command: np.ndarray, dt: float
    ) -> None:
        """Advance the heading frame and the gait by ``dt`` under ``command`` = (vx, vy, yaw_rate)."""
        self._check_bound()
        pose = self.heading.step(command, dt)
        self.gait_state = self.gait.step(pose, self.heading.velocity, dt)
        self._update(model, data, self.p.step_iters)

    def set_hand_targets(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        targets: np.ndarray | None,
        palm_normals: np.ndarray | None = None,
        iters: int | None = None,
    ) -> None:
        """World points [2, 3] (left, right) for the palm centres; None (or a NaN row) = arm at rest.

        ``palm_normals`` [2, 3] (optional, NaN row = default) are soft targets for the
        direction out of each palm; the default is straight down. The IK runs until
        converged, at most ``iters`` iterations (default ``params.solve_iters``; a jump
        across the table takes ~20-30 ms). When streaming targets every control step,
        pass ``iters=params.step_iters``: the solve is warm-started. Later ``locomote``
        calls keep tracking the targets (they are world points: walking away leaves the
        hands behind until the targets move).
        """
        self._check_bound()
        if targets is None:
            self.hand_targets[:] = np.nan
        else:
            t = np.asarray(targets, float)
            if t.shape != (2, 3):
                raise ValueError(
                    f"targets must have shape (2, 3) (left, right palm), got {t.shape}"
                )
            self.hand_targets[:] = t
        if palm_normals is None:
            self.palm_normals[:] = np.nan
        else:
            n = np.asarray(palm_normals, float)
            if n.shape != (2, 3):
                raise ValueError(f"palm_normals must have shape (2, 3), got {n.shape}")
            self.palm_normals[:] = n
        self._update(model, data, self.p.solve_iters if iters is None else iters)

    def set_gaze_target(
        self, model: mujoco.MjModel, data: mujoco.MjData, point: np.ndarray | None
    ) -> None:
        """Look at a world ``point`` (None: at the hand targets if any, else ahead and down)."""
        self._check_bound()
        self.gaze_target = None if point is None else np.asarray(point, float).reshape(3)
        self._update(model, data, self.p.solve_iters)

    def set_hand_closure(
        self, model: mujoco.MjModel, data: mujoco.MjData, closure: Sequence[float]
    ) -> None:
        """Hand closure (left, right) in [0, 1]; visual only (curls fingers, grasps nothing)."""
        self._check_bound()
        c = np.asarray(closure, float).reshape(-1)
        if c.shape != (2,):
            raise ValueError(f"closure must be two numbers (left, right), got {closure!r}")
        self.closure[:] = np.clip(c, 0.0, 1.0)
        self._update(model, data, 0)

    def attach_object(
        self, model: mujoco.MjModel, data: mujoco.MjData, body: str, hand: str | None = None
    ) -> str:
        """Carry free body ``body`` rigidly with a palm (nearest one if ``hand`` is None); returns the hand.

        The object keeps its current pose relative to the palm; each later update writes
        its free joint from the palm pose. While held it is gravity-compensated and its
        velocity is zeroed, so physics steps between updates do not drop it.
        """
        self._check_bound()
        if self.graspables is not None and body not in self.graspables:
            raise KeyError(
                f"attach_object: {body!r} is not a registered graspable; known: {self.graspables}"
            )
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if bid < 0:
            raise KeyError(f"attach_object: no body named {body!r} in the model")
        j = int(model.body_jntadr[bid])
        if model.body_jntnum[bid] != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(
                f"attach_object: {body!r} has no free joint; only free objects can be carried"
            )
        if self.held is not None:
            self.release_object(model, data)
        if hand is None:
            d = [np.linalg.norm(data.site_xpos[s] - data.xpos[bid]) for s in self._palm]
            hand = SIDES[int(np.argmin(d))]
        if hand not in SIDES:
            raise ValueError(f"hand must be 'left', 'right' or None, got {hand!r}")
        site = self._palm[SIDES.index(hand)]
        r_palm = data.site_xmat[site].reshape(3, 3)
        self._held_rel_pos = r_palm.T @ (data.xpos[bid] - data.site_xpos[site])
        self._held_rel_rot = r_palm.T @ data.xmat[bid].reshape(3, 3)
        self._held_gravcomp = float(model.body_gravcomp[bid])
        self._held_qadr, self._held_dof, self._held_body = (
            int(model.jnt_qposadr[j]),
            int(model.jnt_dofadr[j]),
            bid,
        )
        self._held_site = site
        self.held, self.held_hand = body, hand
        model.body_gravcomp[bid] = 1.0
        self._carry(data)
        mujoco.mj_forward(model, data)
        return hand

    def release_object(self, model: mujoco.MjModel, data: mujoco.MjData) -> str | None:
        """Let go of the carried object (it falls under physics from rest); returns its name."""
        name = self.held
        if name is not None:
            model.body_gravcomp[self._held_body] = self._held_gravcomp
            data.qvel[self._held_dof : self._held_dof + 6] = 0.0
            self.held = None
        return name

    # ------------------------------------------------------------------ reading

    def keypoints(self, model: mujoco.MjModel, data: mujoco.MjData) -> Keypoints:
        """World head pose (between the eyes; x forward, z up), palm centres, sole centres."""
        self._check_bound()
        return Keypoints(
            head_pos=data.site_xpos[self._head].copy(),
            head_rot=data.site_xmat[self._head].reshape(3, 3).copy(),
            hands=np.stack([data.site_xpos[s] for s in self._palm]).copy(),
            feet=np.stack([data.site_xpos[s] for s in self._sole]).copy(),
        )

    @property
    def cameras(self) -> dict[str, str]:
        return {
            "head": f"{PREFIX}head_cam",
            "wrist_left": f"{PREFIX}wrist_left_cam",
            "wrist_right": f"{PREFIX}wrist_right_cam",
        }

    @property
    def pose(self) -> np.ndarray:
        """Heading frame (x, y, yaw) on the floor: where the body stands and faces."""
        return self.heading.pose.copy()

    def hand_error(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """Distance (m) of each palm from its target (NaN without a target)."""
        return np.array(
            [np.linalg.norm(data.site_xpos[s] - t) for s, t in zip(self._palm, self.hand_targets)]
        )

    # ------------------------------------------------------------------ internals

    def _place(self, model, data, pose: np.ndarray, bob: float, gait: GaitState) -> None:
        """Put the mocap pelvis above heading ``pose``."""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        data.mocap_pos[self._mocap] = [
            x - c * self.p.pelvis_back,
            y - s * self.p.pelvis_back,
            self.pelvis_height + bob,
        ]
        data.mocap_quat[self._mocap] = yaw_quat(yaw)
        self._feet_targets = gait.feet_pos.copy()
        self._feet_yaw = gait.feet_yaw.copy()

    def _update(self, model, data, iters: int) -> None:
        gait = self.gait_state
        bob = (
            self.p.bob * float(np.sin(np.pi * gait.swing.max())) if not gait.contact.all() else 0.0
        )
        self._place(model, data, self.heading.pose, bob, gait)
        self._solve(model, data, iters)
        for i, s in enumerate(SIDES):
            data.qpos[self._finger_qadr[s]] = self.closure[i] * FINGER_CLOSED
        data.qpos[self._toe_qadr] = 0.0
        data.qvel[self._all_dof] = 0.0
        if self.held is not None:
            mujoco.mj_kinematics(model, data)
            self._carry(data)
        mujoco.mj_forward(model, data)

    def _carry(self, data) -> None:
        r_palm = data.site_xmat[self._held_site].reshape(3, 3)
        pos = data.site_xpos[self._held_site] + r_palm @ self._held_rel_pos
        a = self._held_qadr
        data.qpos[a : a + 3] = pos
        data.qpos[a + 3 : a + 7] = mat_to_quat(r_palm @ self._held_rel_rot)
        data.qvel[self._held_dof : self._held_dof + 6] = 0.0

    def _gaze_point(self) -> np.ndarray:
        if self.gaze_target is not None:
            return self.gaze_target
        active = ~np.isnan(self.hand_targets).any(axis=1)
        if active.any():
            return self.hand_targets[active].mean(axis=0)
        x, y, yaw = self.heading.pose
        d = self.p.gaze_distance
        return np.array([x + d * math.cos(yaw), y + d * math.sin(yaw), self.p.gaze_height])

    def _solve(self, model, data, iters: int, rest_gain: float = 0.3) -> None:
        """Whole-body IK: damped least squares over a three-level task hierarchy.

        1. primary: both soles (position + flat orientation at the gait's foothold and
           yaw) and each palm that has a target (position);
        2. secondary, in the null space of 1: palm normals (default: straight down)
           and the head's forward axis (pointing at the gaze point);
        3. posture, in the null space of 1 and 2: back towards the rest pose (arms
           without a target go straight to rest).

        Joint mobilities make the spine 4x stiffer than the limbs, so reaching bends
        the arms first and the back only as needed; level 2 moves only arms and neck. Each iteration is one
        ``mj_kinematics`` + ``mj_comPos`` on the shared ``data`` plus five site Jacobians.
        """
        n = len(self._qadr)
        mobility = np.ones(n)
        mobility[self._slices["spine"]] = 0.25
        local = np.ones(n)  # palm normals and gaze use only the arms and neck, not back or legs
        for g in ("spine", "leg_left", "leg_right"):
            local[self._slices[g]] = 0.0
        gains = np.full(n, rest_gain)
        for i, s in enumerate(SIDES):
            if np.isnan(self.hand_targets[i]).any():
                gains[self._slices[f"arm_{s}"]] = 1.0  # no task moves it: go to rest directly
        q = self._q
        data.qpos[self._qadr] = q
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        gaze = self._gaze_point()
        eye = np.eye(n)
        for _ in range(max(iters, 1)):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            rows1, errs1, rows2, errs2 = [], [], [], []
            for i, site in enumerate(self._sole):
                mujoco.mj_jacSite(model, data, jacp, jacr, site)
                rows1 += [jacp[:, self._dof], 0.5 * jacr[:, self._dof]]
                errs1 += [
                    self._feet_targets[i] - data.site_xpos[site],
                    0.5
                    * rotation_error(
                        yaw_mat(self._feet_yaw[i]), data.site_xmat[site].reshape(3, 3)
                    ),
                ]
            for i, site in enumerate(self._palm):
                if np.isnan(self.hand_targets[i]).any():
                    continue
                mujoco.mj_jacSite(model, data, jacp, jacr, site)
                rows1.append(jacp[:, self._dof].copy())
                errs1.append(self.hand_targets[i] - data.site_xpos[site])
                normal = self.palm_normals[i]
                normal = np.array([0.0, 0.0, -1.0]) if np.isnan(normal).any() else normal
                rows2.append(self.p.palm_weight * jacr[:, self._dof])
                errs2.append(
                    self.p.palm_weight
                    * _align_error(data.site_xmat[site].reshape(3, 3)[:, 2], normal)
                )
            mujoco.mj_jacSite(model, data, jacp, jacr, self._head)
            rows2.append(self.p.gaze_weight * jacr[:, self._dof])
            # point the head's x axis at the gaze point; roll is left to the posture level
            # (a full look-at orientation fights the neck's joint limits when looking down)
            look = gaze - data.site_xpos[self._head]
            errs2.append(
                self.p.gaze_weight
                * _align_error(data.site_xmat[self._head].reshape(3, 3)[:, 0], look)
            )
            J1, e1 = np.concatenate(rows1), np.concatenate(errs1)
            J2, e2 = np.concatenate(rows2), np.concatenate(errs2)
            posture = gains * (self._q_rest - q)
            reached = np.abs(e1).max() < self.p.tol
            if (
                reached
                and np.abs(e2).max() < 10 * self.p.tol
                and np.abs(posture).max() < self.p.tol
            ):
                break
            free = mobility.copy()
            for _ in range(4):  # joints at a limit and pushed outwards drop out, then re-solve
                P1 = _dpinv(J1, free, self.p.damping)
                dq = P1 @ e1
                N1 = eye - P1 @ J1
                dq += N1 @ (_dpinv(J2 @ N1, free * local, 2 * self.p.damping) @ (e2 - J2 @ dq))
                Ja = np.concatenate([J1, J2])
                dq += (eye - _dpinv(Ja, free, self.p.damping) @ Ja) @ (posture * (free > 0))
                stuck = ((q <= self._lo + 1e-6) & (dq < 0)) | ((q >= self._hi - 1e-6) & (dq > 0))
                stuck &= free > 0
                if not stuck.any():
                    break
                free[stuck] = 0.0
            q_new = np.clip(q + np.clip(dq, -0.3, 0.3), self._lo, self._hi)
            settled = np.abs(q_new - q).max() < 2e-3  # lower levels no longer improving
            q = q_new
            data.qpos[self._qadr] = q
            if reached and settled:
                break
        self._q = q


def _dpinv(J: np.ndarray, mobility: np.ndarray, damping: float) -> np.ndarray:
    """Damped, mobility-weighted pseudo-inverse ``M J^T (J M J^T + damping^2 I)^-1``."""
    JM = J * mobility
    return JM.T @ np.linalg.inv(JM @ J.T + damping**2 * np.eye(len(J)))


def _align_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Axis-angle rotating unit vector ``current`` onto ``target`` (robust when they are opposite)."""
    target = target / np.linalg.norm(target)
    axis = np.cross(current, target)
    s, c = np.linalg.norm(axis), float(current @ target)
    if s < 1e-9:
        if c > 0:
            return np.zeros(3)
        axis = np.cross(current, [1.0, 0.0, 0.0] if abs(current[0]) < 0.9 else [0.0, 1.0, 0.0])
        s = np.linalg.norm(axis)
    return axis / s * math.atan2(s, c)


# ---------------------------------------------------------------------- helpers


def _all_defaults(spec: mujoco.MjSpec):
    """Every default class of ``spec`` (walking the class tree from 'main')."""
    out, todo = [], [spec.default]
    while todo:
        d = todo.pop()
        out.append(d)
        todo.extend(getattr(d, "children", []) or [])
    if len(out) == 1:  # older bindings expose no children: look the CMU classes up by name
        for name in ("humanoid", "stiff_low", "stiff_medium", "stiff_high", "touch"):
            d = spec.find_default(name)
            if d is not None:
                out.append(d)
    return out


def _material_of(geom: str) -> str:
    """Clothing by body part: skin on the head and hands, a shirt on torso and arms, trousers, shoes."""
    if geom in ("leye", "reye"):
        return "eyes"
    if any(k in geom for k in ("head", "hand", "finger", "thumb", "upperneck", "wrist")):
        return "skin"
    if any(k in geom for k in ("foot", "toes")):
        return "shoes"
    if any(k in geom for k in ("femur", "tibia", "calf", "hipjoint", "root")):
        return "trousers"
    return "shirt"


def _measure_soles(cmu: mujoco.MjSpec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Sole frame (pos, quat) in each foot body's frame, measured from the foot geoms.

    The sole plane touches the heel (rear end of the middle foot capsule) and the two
    outer toe spheres; its origin is midway between heel and toe contacts, x points
    from heel to toes, z out of the sole (towards the ankle).
    """
    model = cmu.copy().compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    out = {}
    for side in SIDES:
        c = side[0]
        foot = model.body(f"{c}foot").id
        r_f, p_f = data.xmat[foot].reshape(3, 3), data.xpos[foot]

        def local(p, r_f=r_f, p_f=p_f):
            return r_f.T @ (p - p_f)

        g = model.geom(f"{c}foot1").id
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        radius, half = model.geom_size[g, 0], model.geom_size[g, 1]
        ends = [data.geom_xpos[g] + s * half * axis for s in (1, -1)]
        toes = [data.geom_xpos[model.geom(f"{c}toes{i}").id] for i in (0, 2)]
        toe_mid = 0.5 * (toes[0] + toes[1])
        heel = max(ends, key=lambda e: np.linalg.norm(e - toe_mid))  # the end away from the toes
        heel, t0, t1, tm = local(heel), local(toes[0]), local(toes[1]), local(toe_mid)
        normal = np.cross(t0 - heel, t1 - heel)
        normal /= np.linalg.norm(normal)
        if normal @ (-heel) < 0:  # point from the sole towards the ankle (foot origin)
            normal = -normal
        x = tm - heel
        x -= (x @ normal) * normal
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(normal, x), normal], axis=1)
        origin = 0.5 * (heel + tm) - radius * normal
        out[side] = (origin, mat_to_quat(rot))
    return out
