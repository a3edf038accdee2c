"""The Unitree G1 embodiment: a kinematic whole-body-controlled lower body and a simulated upper body.

DESIGN.md, "Simulation" and "G1 facts". ``G1Robot`` builds the G1 of the
``robosuite-models`` wheel with its two three-finger grippers as a ``mujoco.MjSpec`` and
attaches it to the world spec. How each part moves:

* **Root / pelvis.** The G1's ``base`` body loses its free joint and becomes a mocap
  body ``g1/base``: a floor-level *heading frame* (x forward, y left, z up) that
  ``locomote`` moves by integrating the command ``(vx, vy, yaw_rate)``
  (``wbc.HeadingIntegrator``). The pelvis is a rigid child of it at height
  ``pelvis_height``, i.e. welded to the mocap with no compliance: this is exact,
  costs no constraint rows and cannot drift (a free joint + weld equality would be
  soft and slower). Moving a mocap body applies no inertial forces to its children.
* **Legs** (6 joints each) are kinematic: ``locomote`` advances the gait
  (``wbc.GaitGenerator``) and writes the joint angles from the leg IK
  (``wbc.LegIK``) into ``qpos`` (``qvel`` = 0). Leg bodies have gravity
  compensation, no actuators and no collisions, so between two ``locomote`` calls
  physics leaves them where they are. The feet (sites ``g1/l_foot``, ``g1/r_foot``,
  soles ``g1/l_sole``, ``g1/r_sole``) are therefore exactly where the gait says.
* **Torso yaw and arms** (1 + 2 x 5 joints) are simulated: position actuators with
  joint damping and armature, plus gravity compensation (as the feed-forward term of a
  real arm controller). The G1 has no neck joints: the head is part of the torso.
* **Hands**: the 7 finger joints per gripper have position actuators; one closure
  value in [0, 1] per hand interpolates all 7 targets between open (all zero,
  fingers straight, thumb spread) and closed.
* **Grasp assist** (``GraspAssist``): see its docstring. Grasps are assisted: a
  weld engages when the commanded closure passes 0.5 with the object inside the hand.

Names: every element gets ``prefix`` (default ``"g1/"``); the grippers' elements also
carry ``lg_`` / ``rg_`` (DESIGN.md: needed because the gripper's ``eef`` collides with
the G1's ``left_eef``), e.g. ``g1/lg_l_one_joint``. Cameras: ``g1/head`` (egocentric,
on the front of the head, pitched down at the workspace), ``g1/wrist_left``,
``g1/wrist_right`` (on the palms, looking along the fingers).

Action interface (RISE / Being-M0.7 split between upper body and locomotion; FLOMO /
LaST end-effector mode), see ``G1Robot.action_layout``:

* ``"joint"`` (16): upper-body joint targets [11] (torso, left arm 5, right arm 5,
  radians) | hand closure [2] (left, right) | locomotion (vx, vy, yaw_rate) [3];
* ``"ee"`` (17): left EE delta [6] (dpos xyz in m, drot axis-angle in rad, heading
  frame) | right EE delta [6] | hand closure [2] | locomotion [3].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from wamlab.sim import assets
from wamlab.sim.embodiment import EMBODIMENT_ROBOT, Embodiment, Keypoints
from wamlab.sim.ik import ee_delta_to_joint_targets
from wamlab.sim.transforms import look_at_quat, mat_to_quat, quat_to_mat, yaw_mat
from wamlab.sim.wbc import GaitGenerator, GaitParams, GaitState, HeadingIntegrator, LegIK

SIDES = ("left", "right")
TORSO_JOINT = "torso_joint"
ARM_JOINTS = {
    side: [
        f"{s}_{j}_joint"
        for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow_pitch", "elbow_roll")
    ]
    for side, s in (("left", "l"), ("right", "r"))
}
LEG_JOINTS = {
    side: [
        f"{s}_leg_{j}_joint"
        for j in ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
    ]
    for side, s in (("left", "l"), ("right", "r"))
}
GRIPPER_PREFIX = {"left": "lg_", "right": "rg_"}
FINGERS = ("zero", "one", "two", "three", "four", "five", "six")
FINGER_JOINTS = {
    side: [f"{GRIPPER_PREFIX[side]}{side[0]}_{f}_joint" for f in FINGERS] for side in SIDES
}
FINGER_BODIES = {
    side: [f"{GRIPPER_PREFIX[side]}{side[0]}_{f}_link" for f in FINGERS] for side in SIDES
}
HAND_BODY = {side: f"{GRIPPER_PREFIX[side]}{side}_hand" for side in SIDES}
# Closed finger targets (rad); open is all zero. The signs follow the wheel's gripper
# model (thumb joints one/two curl one way, the two fingers the other; mirrored for the
# right hand); the zero joint (thumb rotation) stays put.
_LEFT_CLOSED = np.array([0.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
HAND_CLOSED = {"left": _LEFT_CLOSED, "right": -_LEFT_CLOSED}
# Grasp centre in the palm frame, between thumb and fingers at half closure. The palm
# frame is aligned with the pelvis in the zero arm pose: x along the fingers, z up, and
# the thumb towards the body's midline (-y for the left hand, +y for the right).
PALM_CENTRE = {"left": np.array([0.11, -0.05, -0.004]), "right": np.array([0.11, 0.05, -0.004])}
FOOT_SITES = {"left": "l_foot", "right": "r_foot"}
SOLE_SITES = {"left": "l_sole", "right": "r_sole"}
FOOT_BODIES = {"left": "l_ankle_roll_link", "right": "r_ankle_roll_link"}
ARM_ROOTS = ("l_shoulder_pitch_link", "r_shoulder_pitch_link")  # arm/hand subtrees keep collisions
CAMERAS = {"head": "head", "wrist_left": "wrist_left", "wrist_right": "wrist_right"}
# A ready posture: upper arms slightly forward, forearms forward; palm centres ~0.36 m in
# front of the pelvis at ~0.83 m height, just above a 0.72-0.75 m table.
HOME_UPPER = {
    "l_shoulder_pitch_joint": -0.25,
    "r_shoulder_pitch_joint": -0.25,
    "l_elbow_pitch_joint": 0.1,
    "r_elbow_pitch_joint": 0.1,
}


@dataclass
class G1Config:
    """Build and control parameters of ``G1Robot`` (SI units, radians)."""

    pelvis_height: float = 0.70  # 5.5 cm below the straight-leg height: knees bent for walking
    target_faces: int | None = assets.DEFAULT_TARGET_FACES  # None: original meshes
    torso_kp: float = 400.0
    torso_damping: float = 40.0
    torso_armature: float = 0.1
    torso_force: float = 88.0
    arm_kp: float = 150.0
    arm_damping: float = 5.0
    arm_armature: float = 0.05
    arm_force: float = 25.0
    finger_kp: float = 5.0
    finger_force: float = 1.0
    head_pitch_deg: float = 50.0  # head camera looks this far below the horizon
    head_fovy: float = 80.0
    wrist_fovy: float = 80.0
    max_command: tuple[float, float, float] = (0.6, 0.3, 1.0)  # |vx|, |vy| m/s, |yaw_rate| rad/s
    gait: GaitParams | None = None  # None: G1 defaults (offsets/foot height from the model)
    capture_radius: float = 0.08
    contact_distance: float = 0.02
    grasp_threshold: float = 0.5


def _set_joint(joint, damping: float, armature: float, frictionloss: float = 0.0) -> None:
    """Passive joint parameters (in MuJoCo 4 ``damping`` is a 3-vector; its first entry is linear damping)."""
    joint.damping = [damping, 0.0, 0.0]
    joint.armature = armature
    joint.frictionloss = frictionloss


# ----------------------------------------------------------------------------- grasp assist


@dataclass
class GraspAssist:
    """Weld-assisted grasping (documented simplification; DESIGN.md "Simulation").

    For every (hand, graspable object) pair, ``register`` adds an inactive weld equality
    ``<prefix>grasp_<side>_<object>`` between the palm body and the object body (one
    weld per pair, created before compilation, so object ids are fixed and only
    ``eq_data``/``eq_active`` change at run time). ``update`` then, per hand:

    * engages, when the commanded closure is > ``threshold`` (0.5) and no weld of that
      hand is active, the object whose surface is nearest the palm centre, provided it
      is within ``capture_radius`` of the palm centre *and* within ``contact_distance``
      (2 cm) of one of the hand's collision geoms (both measured with
      ``mj_geomDistance``; the palm centre is a tiny non-colliding probe sphere). The weld's
      relative pose (``model.eq_data[i, 3:10]``) is set to the current hand-object pose,
      so the object keeps the pose in which it was caught, and follows the hand;
    * releases the weld when the closure drops below ``threshold``.

    The fingers still close physically and touch the object; the weld only removes the
    need for force-closure with these small position-controlled fingers. Because
    activation writes ``model.eq_data``, each environment needs its own ``MjModel``.
    """

    prefix: str
    capture_radius: float = 0.08
    contact_distance: float = 0.02
    threshold: float = 0.5
    objects: list[str] = field(default_factory=list)

    def register(self, world, body_names) -> None:
        for name in body_names:
            if world.body(name) is None:
                raise ValueError(f"register_graspables: body {name!r} not in the world spec")
            if name in self.objects:
                continue
            for side in SIDES:
                world.add_equality(
                    name=self.weld_name(side, name),
                    type=mujoco.mjtEq.mjEQ_WELD,
                    objtype=mujoco.mjtObj.mjOBJ_BODY,
                    name1=self.prefix + HAND_BODY[side],
                    name2=name,
                    active=False,
                )
            self.objects.append(name)

    def weld_name(self, side: str, obj: str) -> str:
        return f"{self.prefix}grasp_{side}_{obj}"

    def bind(self, model) -> None:
        def geoms_of(body_id: int, colliding_only: bool) -> list[int]:
            out = []
            for g in range(model.ngeom):
                b = int(model.geom_bodyid[g])
                while b not in (0, body_id):
                    b = int(model.body_parentid[b])
                if b == body_id and (
                    not colliding_only or model.geom_contype[g] or model.geom_conaffinity[g]
                ):
                    out.append(g)
            return out

        self.eq = {
            side: [model.equality(self.weld_name(side, o)).id for o in self.objects]
            for side in SIDES
        }
        self.obj_body = [model.body(o).id for o in self.objects]
        self.obj_geoms = [geoms_of(b, colliding_only=False) for b in self.obj_body]
        self.hand_body = {side: model.body(self.prefix + HAND_BODY[side]).id for side in SIDES}
        self.hand_geoms = {
            side: geoms_of(self.hand_body[side], colliding_only=True) for side in SIDES
        }
        self.probe = {side: model.geom(f"{self.prefix}{side}_palm_probe").id for side in SIDES}
        self.active: dict[str, int | None] = {side: None for side in SIDES}  # index into objects

    def release_all(self, data) -> None:
        for side in SIDES:
            for eq in self.eq[side]:
                data.eq_active[eq] = 0
            self.active[side] = None

    def grasped(self) -> dict[str, str | None]:
        """Object held by each hand (None when the hand's weld is off)."""
        return {s: (None if i is None else self.objects[i]) for s, i in self.active.items()}

    def _candidate(self, model, data, side: str) -> int | None:
        best, best_d = None, np.inf
        palm = data.geom_xpos[self.probe[side]]
        for k, geoms in enumerate(self.obj_geoms):
            # cheap bounding-sphere rejection before the exact distance queries
            if all(
                np.linalg.norm(data.geom_xpos[g] - palm) - model.geom_rbound[g]
                > self.capture_radius
                for g in geoms
            ):
                continue
            d_palm = min(
                mujoco.mj_geomDistance(model, data, self.probe[side], g, self.capture_radius, None)
                for g in geoms
            )
            if d_palm >= self.capture_radius or d_palm >= best_d:
                continue
            d_hand = min(
                mujoco.mj_geomDistance(model, data, h, g, self.contact_distance, None)
                for h in self.hand_geoms[side]
                for g in geoms
            )
            if d_hand <= self.contact_distance:
                best, best_d = k, d_palm
        return best

    def update(self, model, data, closure) -> None:
        """Engage/release the welds for commanded ``closure`` = (left, right) in [0, 1]."""
        if not self.objects:
            return
        for side, c in zip(SIDES, closure):
            k = self.active[side]
            if k is not None:
                if c < self.threshold:
                    data.eq_active[self.eq[side][k]] = 0
                    self.active[side] = None
                continue
            if c <= self.threshold:
                continue
            k = self._candidate(model, data, side)
            if k is None:
                continue
            h, o = self.hand_body[side], self.obj_body[k]
            r_h = data.xmat[h].reshape(3, 3)
            eq = self.eq[side][k]
            model.eq_data[eq, 0:3] = 0.0  # anchor at the object's origin
            model.eq_data[eq, 3:6] = r_h.T @ (data.xpos[o] - data.xpos[h])  # object in palm frame
            model.eq_data[eq, 6:10] = mat_to_quat(r_h.T @ data.xmat[o].reshape(3, 3))
            data.eq_active[eq] = 1
            self.active[side] = k


# ----------------------------------------------------------------------------- robot


class G1Robot(Embodiment):
    """Unitree G1 with three-finger grippers (see the module docstring for the control model).

    Use: ``robot.attach(world_spec, pos, yaw)``; optionally
    ``robot.register_graspables(world_spec, ["apple", ...])``; compile;
    ``robot.bind(model, data)``; ``robot.reset(model, data, pos, yaw)``; then per control
    step ``robot.apply_action(model, data, action, dt)`` (or the three setters) followed
    by ``mj_step`` substeps.
    """

    name = EMBODIMENT_ROBOT
    # entries of ``proprioception`` that make up ``proprioception_vector`` (35 floats)
    PROPRIO_KEYS = (
        "joint_pos",
        "joint_vel",
        "hand_closure",
        "gravity",
        "base_lin_vel",
        "base_ang_vel",
        "gait_phase",
    )

    def __init__(self, prefix: str = "g1/", config: G1Config | None = None):
        self.prefix = prefix
        self.cfg = config or G1Config()
        self.integrator = HeadingIntegrator(*self.cfg.max_command)
        self.grasp = GraspAssist(
            prefix, self.cfg.capture_radius, self.cfg.contact_distance, self.cfg.grasp_threshold
        )
        self._attached = False
        self._bound = False
        self._closure = np.zeros(2)

    # ------------------------------------------------------------------ names

    def full(self, name: str) -> str:
        """Model name of a robot element (``prefix + name``)."""
        return self.prefix + name

    @property
    def cameras(self) -> dict[str, str]:
        return {k: self.full(v) for k, v in CAMERAS.items()}

    @property
    def upper_body_joint_names(self) -> list[str]:
        """The 11 joint-target dims, in action order: torso yaw, left arm (5), right arm (5)."""
        return [self.full(j) for j in (TORSO_JOINT, *ARM_JOINTS["left"], *ARM_JOINTS["right"])]

    def arm_joint_names(self, side: str) -> list[str]:
        return [self.full(j) for j in ARM_JOINTS[self._side(side)]]

    def leg_joint_names(self, side: str) -> list[str]:
        return [self.full(j) for j in LEG_JOINTS[self._side(side)]]

    def finger_joint_names(self, side: str) -> list[str]:
        return [self.full(j) for j in FINGER_JOINTS[self._side(side)]]

    def palm_site(self, side: str) -> str:
        return self.full(f"{self._side(side)}_palm")

    @staticmethod
    def _side(side: str) -> str:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        return side

    @property
    def action_dims(self) -> dict[str, int]:
        """Sizes of the action parts and of the two full layouts (``"joint"``, ``"ee"``)."""
        return {"upper_body": 11, "hands": 2, "locomotion": 3, "ee_arm": 6, "joint": 16, "ee": 17}

    @staticmethod
    def action_layout(mode: str = "joint") -> dict[str, slice]:
        """Named slices of a flat action vector in ``mode`` "joint" (16) or "ee" (17)."""
        if mode == "joint":
            return {"upper_body": slice(0, 11), "hands": slice(11, 13), "locomotion": slice(13, 16)}
        if mode == "ee":
            return {
                "ee_left": slice(0, 6),
                "ee_right": slice(6, 12),
                "hands": slice(12, 14),
                "locomotion": slice(14, 17),
            }
        raise ValueError(f"mode must be 'joint' or 'ee', got {mode!r}")

    # ------------------------------------------------------------------ building

    def build_spec(self) -> mujoco.MjSpec:
        """The robot alone as an ``MjSpec`` (unprefixed names; ``attach`` adds the prefix)."""
        cfg = self.cfg
        paths = assets.g1_assets()
        spec = mujoco.MjSpec.from_file(str(paths.robot_xml))
        assets.decimate_spec_meshes(spec, cfg.target_faces)
        # The wheel's actuators are torque motors on all 23 joints; ours are added below.
        for act in list(spec.actuators):
            spec.delete(act)
        # Grippers at the arm mounts. The extra half turn about the mount's y axis makes
        # the fingers point out of the forearm (attached as is, they point back into it).
        for side, xml in (("left", paths.left_gripper_xml), ("right", paths.right_gripper_xml)):
            gspec = mujoco.MjSpec.from_file(str(xml))
            assets.decimate_spec_meshes(gspec, cfg.target_faces)
            for act in list(gspec.actuators):
                gspec.delete(act)
            mount = spec.body(f"{side}_mount")
            mount.add_frame(quat=[0.0, 0.0, 1.0, 0.0]).attach_body(
                gspec.body(f"{side}_hand"), GRIPPER_PREFIX[side], ""
            )

        # Root: the free-floating base becomes the mocap heading frame; the pelvis sits on it.
        base = spec.body("base")
        for j in list(base.joints):
            spec.delete(j)
        base.mocap = True
        spec.body("pelvis").pos = [0.0, 0.0, cfg.pelvis_height]

        # Collisions: only arms and hands collide; the kinematic rest is out of the contact
        # pipeline. Collision geoms go to group 3 (not rendered by default).
        assets.configure_collisions(spec, ARM_ROOTS)
        for side in SIDES:  # no contacts inside a hand (palm hull vs finger links)
            hand = [HAND_BODY[side], *FINGER_BODIES[side]]
            for i, a in enumerate(hand):
                for b in hand[i + 1 :]:
                    spec.add_exclude(bodyname1=a, bodyname2=b)

        # Hide the wheel's marker sites (some are in rendered groups, e.g. the grippers'
        # 0.5 m "grip_site_cylinder"): cameras must not see them.
        for site in spec.sites:
            site.group = 5

        # Gravity compensation everywhere: kinematic legs stay put, arms hold themselves up.
        for body in spec.bodies:
            if body.name != "base":
                body.gravcomp = 1.0
        for side in SIDES:
            for name in LEG_JOINTS[side]:
                _set_joint(spec.joint(name), damping=10.0, armature=0.1)

        # Actuated upper body.
        def position_actuator(joint: str, kp: float, force: float):
            jnt = spec.joint(joint)
            act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=kp)
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = list(jnt.range)
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-force, force]

        _set_joint(spec.joint(TORSO_JOINT), cfg.torso_damping, cfg.torso_armature)
        position_actuator(TORSO_JOINT, cfg.torso_kp, cfg.torso_force)
        for side in SIDES:
            for name in ARM_JOINTS[side]:
                _set_joint(spec.joint(name), cfg.arm_damping, cfg.arm_armature)
                position_actuator(name, cfg.arm_kp, cfg.arm_force)
        for side in SIDES:
            for name in FINGER_JOINTS[side]:
                position_actuator(name, cfg.finger_kp, cfg.finger_force)

        # Sites: grasp centres (+ a non-colliding probe sphere for distance queries) and soles.
        for side in SIDES:
            hand = spec.body(HAND_BODY[side])
            hand.add_site(
                name=f"{side}_palm",
                pos=PALM_CENTRE[side],
                size=[0.01, 0, 0],
                rgba=[0, 1, 0, 0.5],
                group=5,
            )
            hand.add_geom(
                name=f"{side}_palm_probe",
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.002, 0, 0],
                pos=PALM_CENTRE[side],
                contype=0,
                conaffinity=0,
                group=5,
                density=0.0,
                rgba=[0, 1, 0, 0],
            )
            foot = spec.body(FOOT_BODIES[side])
            foot.add_site(
                name=SOLE_SITES[side], pos=[0.037, 0.0, -0.036], size=[0.01, 0, 0], group=5
            )

        # Cameras. Head: front of the head (torso frame; the torso frame's origin is the
        # pelvis), pitched down at the workspace like the G1's head depth camera.
        pitch = np.deg2rad(cfg.head_pitch_deg)
        head_pos = np.array([0.07, 0.0, 0.44])
        spec.body("torso_link").add_camera(
            name=CAMERAS["head"],
            pos=head_pos,
            quat=look_at_quat(head_pos, head_pos + [np.cos(pitch), 0.0, -np.sin(pitch)]),
            fovy=cfg.head_fovy,
        )
        # Wrists: behind and above the palm, looking along the fingers at the grasp centre.
        for side in SIDES:
            sign = -1.0 if side == "left" else 1.0
            pos = np.array([-0.02, sign * 0.05, 0.06])
            target = PALM_CENTRE[side] + [0.05, 0.0, 0.0]
            spec.body(HAND_BODY[side]).add_camera(
                name=CAMERAS[f"wrist_{side}"],
                pos=pos,
                quat=look_at_quat(pos, target),
                fovy=cfg.wrist_fovy,
            )
        return spec

    def attach(self, world, pos: np.ndarray, yaw: float) -> None:
        """Attach the robot (mocap root ``<prefix>base``) to ``world.worldbody`` at (x, y) ``pos`` facing ``yaw``."""
        if self._attached:
            raise RuntimeError("G1Robot.attach: this robot is already attached to a world spec")
        pos = np.asarray(pos, dtype=np.float64).reshape(-1)
        if pos.shape[0] not in (2, 3):
            raise ValueError(f"attach: pos must be (x, y) or (x, y, z), got {pos!r}")
        self._spec = self.build_spec()
        frame = world.worldbody.add_frame(pos=[pos[0], pos[1], 0.0], quat=mat_to_quat(yaw_mat(yaw)))
        frame.attach_body(self._spec.body("base"), self.prefix, "")
        self._attached = True

    def register_graspables(self, world, body_names) -> None:
        """Add the inactive grasp welds for ``body_names`` (world body names); call after ``attach``, before compiling."""
        if not self._attached:
            raise RuntimeError("register_graspables: call attach(world, ...) first")
        self.grasp.register(world, list(body_names))

    # ------------------------------------------------------------------ binding

    def bind(self, model, data) -> None:
        def ids(obj, names):
            out = []
            for n in names:
                i = mujoco.mj_name2id(model, obj, n)
                if i < 0:
                    raise ValueError(
                        f"G1Robot.bind: {obj.name[6:].lower()} {n!r} not in the model (attached with prefix {self.prefix!r}?)"
                    )
                out.append(i)
            return np.array(out, dtype=int)

        J, A, S, B, C = (
            mujoco.mjtObj.mjOBJ_JOINT,
            mujoco.mjtObj.mjOBJ_ACTUATOR,
            mujoco.mjtObj.mjOBJ_SITE,
            mujoco.mjtObj.mjOBJ_BODY,
            mujoco.mjtObj.mjOBJ_CAMERA,
        )
        self.model = model
        base = ids(B, [self.full("base")])[0]
        self.mocap_id = int(model.body_mocapid[base])
        self.base_body = int(base)
        self.pelvis_body = int(ids(B, [self.full("pelvis")])[0])
        upper = self.upper_body_joint_names
        self.upper_jnt = ids(J, upper)
        self.upper_qadr = model.jnt_qposadr[self.upper_jnt].copy()
        self.upper_dof = model.jnt_dofadr[self.upper_jnt].copy()
        self.upper_act = ids(A, upper)
        self.upper_range = model.jnt_range[self.upper_jnt].copy()
        self.finger_qadr, self.finger_dof, self.finger_act, self.hand_open, self.hand_closed = (
            {},
            {},
            {},
            {},
            {},
        )
        for side in SIDES:
            names = self.finger_joint_names(side)
            jnt = ids(J, names)
            rng = model.jnt_range[jnt]
            self.finger_qadr[side] = model.jnt_qposadr[jnt].copy()
            self.finger_dof[side] = model.jnt_dofadr[jnt].copy()
            self.finger_act[side] = ids(A, names)
            self.hand_open[side] = np.clip(np.zeros(7), rng[:, 0], rng[:, 1])
            self.hand_closed[side] = np.clip(HAND_CLOSED[side], rng[:, 0], rng[:, 1])
        self.head_site = int(ids(S, [self.full("head")])[0])
        self.palm_sites = {s: int(ids(S, [self.palm_site(s)])[0]) for s in SIDES}
        self.sole_sites = {s: int(ids(S, [self.full(SOLE_SITES[s])])[0]) for s in SIDES}
        self.foot_sites = {s: int(ids(S, [self.full(FOOT_SITES[s])])[0]) for s in SIDES}
        ids(C, list(self.cameras.values()))

        # Legs: IK per leg in the pelvis frame, and a gait whose nominal footholds are the
        # straight-leg foot positions (hips above feet) with the foot site's height above its sole.
        self.leg_ik, self.leg_qadr, self.leg_dof = {}, {}, {}
        for side in SIDES:
            self.leg_ik[side] = LegIK(model, self.full("pelvis"), self.full(FOOT_SITES[side]))
            jnt = ids(J, self.leg_joint_names(side))
            self.leg_qadr[side] = model.jnt_qposadr[jnt].copy()
            self.leg_dof[side] = model.jnt_dofadr[jnt].copy()
        offsets = np.array([self.leg_ik[s].forward(np.zeros(6))[0][:2] for s in SIDES])
        sole = -model.site_pos[self.sole_sites["left"]][2]
        params = self.cfg.gait or GaitParams(foot_offsets=offsets, foot_height=float(sole))
        self.gait = GaitGenerator(params)
        self._scratch = mujoco.MjData(model)
        self.grasp.bind(model)
        self._bound = True
        self._gait_state: GaitState | None = None

    def _require_bound(self, what: str) -> None:
        if not self._bound:
            raise RuntimeError(f"G1Robot.{what}: call bind(model, data) after compiling the world")

    def scratch_data(self, model) -> mujoco.MjData:
        """A private ``MjData`` of the bound model (IK iterates on it)."""
        self._require_bound("scratch_data")
        if model is not self.model:
            return mujoco.MjData(model)
        return self._scratch

    # ------------------------------------------------------------------ state

    def reset(self, model, data, pos: np.ndarray, yaw: float) -> None:
        """Stand at floor position ``pos`` (x, y) facing ``yaw``: feet together under the hips, ready posture, hands open."""
        self._require_bound("reset")
        self.integrator.reset(float(pos[0]), float(pos[1]), float(yaw))
        self._gait_state = self.gait.reset(self.integrator.pose)
        for side in SIDES:  # converge the leg IK from a bent-knee guess
            self.leg_ik[side].q = np.array([-0.3, 0.0, 0.0, 0.6, -0.3, 0.0])
        self._write_lower_body(data, iters=50)
        home = np.array(
            [HOME_UPPER.get(n[len(self.prefix) :], 0.0) for n in self.upper_body_joint_names]
        )
        data.qpos[self.upper_qadr] = home
        data.qvel[self.upper_dof] = 0.0
        self.set_upper_body_targets(data, home)
        for side in SIDES:
            data.qpos[self.finger_qadr[side]] = self.hand_open[side]
            data.qvel[self.finger_dof[side]] = 0.0
        self.grasp.release_all(data)
        self.set_hands(data, np.zeros(2))
        mujoco.mj_forward(model, data)

    def locomote(self, model, data, command: np.ndarray, dt: float) -> None:
        """Whole-body-controller step: heading frame += integrated (vx, vy, yaw_rate) over ``dt``; gait and legs follow."""
        self._require_bound("locomote")
        pose = self.integrator.step(command, dt)
        self._gait_state = self.gait.step(pose, self.integrator.velocity, dt)
        self._write_lower_body(data)

    def _write_lower_body(self, data, iters: int = 20) -> None:
        x, y, yaw = self.integrator.pose
        data.mocap_pos[self.mocap_id] = [x, y, 0.0]
        data.mocap_quat[self.mocap_id] = mat_to_quat(yaw_mat(yaw))
        pelvis = np.array([x, y, self.cfg.pelvis_height])
        r_inv = yaw_mat(-yaw)
        st = self._gait_state
        for leg, side in enumerate(SIDES):
            target = r_inv @ (st.feet_pos[leg] - pelvis)
            q = self.leg_ik[side].solve(target, yaw_mat(st.feet_yaw[leg] - yaw), iters=iters)
            data.qpos[self.leg_qadr[side]] = q
            data.qvel[self.leg_dof[side]] = 0.0

    def heading_rot(self, data) -> np.ndarray:
        """3x3 rotation of the heading frame (the mocap root) in the world."""
        return quat_to_mat(data.mocap_quat[self.mocap_id])

    @property
    def gait_state(self) -> GaitState | None:
        """The last gait output (feet targets, contacts, phase)."""
        return self._gait_state

    # ------------------------------------------------------------------ upper body and hands

    def set_upper_body_targets(self, data, q_targets) -> None:
        """Position targets of the 11 upper-body joints (order ``upper_body_joint_names``), clipped to their ranges."""
        self._require_bound("set_upper_body_targets")
        q = np.asarray(q_targets, dtype=np.float64).reshape(-1)
        if q.shape != (11,):
            raise ValueError(
                f"q_targets must have 11 entries (torso, left arm 5, right arm 5), got {q.shape}"
            )
        data.ctrl[self.upper_act] = np.clip(q, self.upper_range[:, 0], self.upper_range[:, 1])

    def upper_body_targets(self, data) -> np.ndarray:
        """Current upper-body position targets (a copy of their ``ctrl``)."""
        self._require_bound("upper_body_targets")
        return data.ctrl[self.upper_act].copy()

    def set_hands(self, data, closure) -> None:
        """Hand closure (left, right) in [0, 1] (0 open, 1 closed); also updates the grasp assist."""
        self._require_bound("set_hands")
        c = np.clip(np.asarray(closure, dtype=np.float64).reshape(-1), 0.0, 1.0)
        if c.shape != (2,):
            raise ValueError(f"closure must have 2 entries (left, right), got {c.shape}")
        for side, ci in zip(SIDES, c):
            data.ctrl[self.finger_act[side]] = self.hand_open[side] + ci * (
                self.hand_closed[side] - self.hand_open[side]
            )
        self._closure = c
        self.grasp.update(self.model, data, c)

    def hand_closure(self, data) -> np.ndarray:
        """Measured closure per hand: finger angles projected on the open -> closed line, in [0, 1]."""
        out = np.zeros(2)
        for i, side in enumerate(SIDES):
            d = self.hand_closed[side] - self.hand_open[side]
            out[i] = np.dot(data.qpos[self.finger_qadr[side]] - self.hand_open[side], d) / np.dot(
                d, d
            )
        return np.clip(out, 0.0, 1.0)

    def ee_pose(self, model, data, side: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and 3x3 rotation of the ``side`` palm centre site (the EE)."""
        self._require_bound("ee_pose")
        i = self.palm_sites[self._side(side)]
        return data.site_xpos[i].copy(), data.site_xmat[i].reshape(3, 3).copy()

    def apply_action(self, model, data, action, dt: float, mode: str = "joint") -> None:
        """Apply one flat action (layout ``action_layout(mode)``) and advance the lower body by ``dt``."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        layout = self.action_layout(mode)
        n = self.action_dims[mode]
        if a.shape != (n,):
            raise ValueError(f"action for mode {mode!r} must have {n} entries, got {a.shape}")
        if mode == "joint":
            self.set_upper_body_targets(data, a[layout["upper_body"]])
        else:
            q = self.upper_body_targets(data)
            for side in SIDES:
                delta = a[layout[f"ee_{side}"]]
                q_side = ee_delta_to_joint_targets(self, model, data, side, delta[:3], delta[3:])
                idx = [self.upper_body_joint_names.index(j) for j in self.arm_joint_names(side)]
                q[idx] = q_side[idx]
            self.set_upper_body_targets(data, q)
        self.set_hands(data, a[layout["hands"]])
        self.locomote(model, data, a[layout["locomotion"]], dt)

    # ------------------------------------------------------------------ observations

    def keypoints(self, model, data) -> Keypoints:
        self._require_bound("keypoints")
        return Keypoints(
            head_pos=data.site_xpos[self.head_site].copy(),
            head_rot=data.site_xmat[self.head_site].reshape(3, 3).copy(),
            hands=np.stack([data.site_xpos[self.palm_sites[s]] for s in SIDES]).copy(),
            feet=np.stack([data.site_xpos[self.sole_sites[s]] for s in SIDES]).copy(),
        )

    def proprioception(self, model, data) -> dict[str, np.ndarray]:
        """Robot state (DESIGN.md ``observation.state`` ingredients), float64 arrays.

        ``joint_pos`` / ``joint_vel`` [11]: upper-body joints (action order);
        ``hand_joint_pos`` [14]: fingers (left 7, right 7); ``hand_closure`` [2] measured,
        ``hand_command`` [2]; ``grasping`` [2] (1 where the grasp weld is on);
        ``gravity`` [3]: unit gravity direction in the pelvis frame; ``base_lin_vel`` /
        ``base_ang_vel`` [3]: heading-frame velocity of the base (the integrated command);
        ``leg_joint_pos`` [12]; ``gait_phase`` [2]: (sin, cos) of 2 pi phase;
        ``foot_contact`` [2].
        """
        self._require_bound("proprioception")
        r_pelvis = data.xmat[self.pelvis_body].reshape(3, 3)
        g = model.opt.gravity
        g = g / max(np.linalg.norm(g), 1e-12)
        v = self.integrator.velocity
        st = self._gait_state
        phase = 0.0 if st is None else st.phase
        return {
            "joint_pos": data.qpos[self.upper_qadr].copy(),
            "joint_vel": data.qvel[self.upper_dof].copy(),
            "hand_joint_pos": np.concatenate([data.qpos[self.finger_qadr[s]] for s in SIDES]),
            "hand_closure": self.hand_closure(data),
            "hand_command": self._closure.copy(),
            "grasping": np.array([float(self.grasp.active[s] is not None) for s in SIDES]),
            "gravity": r_pelvis.T @ g,
            "base_lin_vel": np.array([v[0], v[1], 0.0]),
            "base_ang_vel": np.array([0.0, 0.0, v[2]]),
            "leg_joint_pos": np.concatenate([data.qpos[self.leg_qadr[s]] for s in SIDES]),
            "gait_phase": np.array([np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)]),
            "foot_contact": np.ones(2) if st is None else st.contact.astype(np.float64),
        }

    def proprioception_vector(self, model, data) -> np.ndarray:
        """Flat float32 state: ``PROPRIO_KEYS`` concatenated (11+11+2+3+3+3+2 = 35)."""
        p = self.proprioception(model, data)
        return np.concatenate([p[k] for k in self.PROPRIO_KEYS]).astype(np.float32)
