"""The whole-body-controller (WBC) abstraction of the lower body (DESIGN.md, "Simulation").

The papers' humanoids walk with a learned whole-body controller (SONIC in Being-M0.7,
AMO-style controllers in RISE/MIMO) that turns a locomotion command
``(vx, vy, yaw_rate)`` into leg motion. wamlab replaces the learned controller by an
exact, deterministic abstraction with the same interface:

* ``HeadingIntegrator`` integrates the body-frame command into the pose
  ``(x, y, yaw)`` of a floor-level heading frame (the robot's mocap root);
* ``GaitGenerator`` places footholds in the world: stance feet stay where they
  landed, swing feet travel on an arc to a foothold predicted from the command, and
  the gait phase advances in proportion to the commanded speed;
* ``LegIK`` turns each foot target (position + yaw, sole flat) into the joint angles
  of one leg, so the animated feet are where the gait says (they feed the unified
  motion representation of Being-M0.7 §3.2).

The first two know nothing about the body; ``LegIK`` reads any chain of hinge joints
from a compiled ``mujoco.MjModel`` once (the G1's six leg joints, see ``sim.robot``)
and then works in numpy. Everything here is deterministic: the same commands give the
same poses, footholds and joint angles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from wamlab.sim.transforms import quat_to_mat, rotation_error

# ----------------------------------------------------------------------------- heading


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rot2(yaw: float) -> np.ndarray:
    """2x2 rotation by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


class HeadingIntegrator:
    """Pose ``(x, y, yaw)`` of the heading frame, driven by body-frame velocity commands.

    ``integrate`` is exact for a command held constant over ``dt``: the frame moves on
    a circular arc of radius ``|v| / yaw_rate`` (a straight line when ``yaw_rate = 0``),
    using ``sin(h)/h`` so small yaw rates are as accurate as large ones. Commands are
    clipped to the velocity limits first; the clipped command is kept as ``velocity``.
    """

    def __init__(
        self,
        max_vx: float = 0.6,
        max_vy: float = 0.3,
        max_yaw_rate: float = 1.0,
        min_vx: float | None = None,
    ):
        self.max = np.array([max_vx, max_vy, max_yaw_rate], dtype=np.float64)
        self.min = -self.max.copy()
        if min_vx is not None:
            self.min[0] = min_vx
        self.pose = np.zeros(3)
        self.velocity = np.zeros(3)

    def reset(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
        self.pose = np.array([x, y, float(wrap_angle(yaw))])
        self.velocity = np.zeros(3)

    def clip(self, command) -> np.ndarray:
        """Command clipped to the limits (``command`` = (vx, vy, yaw_rate), body frame)."""
        command = np.asarray(command, dtype=np.float64).reshape(-1)
        if command.shape != (3,) or not np.all(np.isfinite(command)):
            raise ValueError(
                f"command must be 3 finite numbers (vx, vy, yaw_rate), got {command!r}"
            )
        return np.clip(command, self.min, self.max)

    @staticmethod
    def integrate(pose, command, dt: float) -> np.ndarray:
        """Pose after holding body-frame ``command`` for ``dt`` seconds (exact)."""
        x, y, yaw = pose
        vx, vy, w = command
        half = 0.5 * w * dt
        mid = yaw + half
        sinc = np.sinc(half / np.pi)  # sin(half) / half, = 1 at half = 0
        # integral of R(yaw(t)) dt over [0, dt] = dt * sinc(half) * R(mid)
        dx = dt * sinc * (np.cos(mid) * vx - np.sin(mid) * vy)
        dy = dt * sinc * (np.sin(mid) * vx + np.cos(mid) * vy)
        return np.array([x + dx, y + dy, float(wrap_angle(yaw + w * dt))])

    def step(self, command, dt: float) -> np.ndarray:
        """Clip ``command``, advance the pose by ``dt`` and return it."""
        if dt < 0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        self.velocity = self.clip(command)
        self.pose = self.integrate(self.pose, self.velocity, dt)
        return self.pose.copy()


# ----------------------------------------------------------------------------- gait


@dataclass
class GaitParams:
    """Gait shape. Lengths in metres, frequencies in gait cycles per second.

    One cycle = one step of each foot: the left foot swings in phase
    ``[0, swing_fraction)``, the right in ``[0.5, 0.5 + swing_fraction)``, both feet are
    down in between (double support).
    """

    foot_offsets: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.12], [0.0, -0.12]]))
    foot_height: float = 0.0  # z of the foot reference point when the foot is down
    step_length: float = (
        0.25  # stride of one foot per cycle at low speed: rate = speed / step_length
    )
    step_height: float = 0.06  # swing apex above foot_height
    swing_fraction: float = 0.4
    max_frequency: float = 1.6
    min_frequency: float = 0.8  # while moving or settling: slow commands take short steps
    turn_radius: float = 0.3  # yaw_rate * turn_radius counts as linear speed
    deadband: float = 0.02  # speeds below this count as standing (the feet re-square when needed)
    max_foot_offset: float = 0.2  # largest horizontal foothold offset from its nominal spot
    settle_tolerance: float = 0.01  # m / rad: feet closer than this to nominal count as squared

    def __post_init__(self):
        self.foot_offsets = np.asarray(self.foot_offsets, dtype=np.float64).reshape(2, 2)
        if not 0.0 < self.swing_fraction < 0.5:
            raise ValueError(f"swing_fraction must be in (0, 0.5), got {self.swing_fraction}")
        if self.step_length <= 0 or self.max_frequency <= 0 or self.min_frequency <= 0:
            raise ValueError("step_length, max_frequency and min_frequency must be > 0")


@dataclass
class GaitState:
    """Output of one gait step (world frame)."""

    phase: float  # gait cycle phase in [0, 1)
    contact: np.ndarray  # [2] bool, foot down (left, right)
    swing: np.ndarray  # [2] swing progress in [0, 1]; 0 for a stance foot
    feet_pos: np.ndarray  # [2, 3] targets of the foot reference points
    feet_yaw: np.ndarray  # [2] foot headings


class GaitGenerator:
    """Footholds and swing arcs for a biped following a heading frame.

    * The phase advances at ``rate = speed / step_length`` cycles/s, where
      ``speed = |(vx, vy)| + turn_radius * |yaw_rate|``, clipped to
      ``[min_frequency, max_frequency]`` while moving; so at low speed every stride has
      length ``step_length``, and above ``step_length * max_frequency`` strides lengthen.
    * At zero command (speed below ``deadband``) the gait finishes the step in
      progress and, if the feet are not at their nominal spots, takes up to two
      settling steps at ``min_frequency``; it then stops in double support with both
      feet down. A creeping body (a tiny command) thus makes an occasional re-squaring
      step instead of marching on the spot.
    * A stance foot never moves. A swing foot goes from its lift-off point to the
      nominal spot under the heading frame predicted (``HeadingIntegrator.integrate``,
      constant command) for the middle of its next stance: the foot lands ahead of
      the hips by half the stance travel, so the body passes over it (Raibert's rule).
      Horizontal motion follows a smoothstep, height a half sine of ``step_height``.
    """

    def __init__(self, params: GaitParams | None = None):
        self.p = params or GaitParams()
        self.reset(np.zeros(3))

    # phase bookkeeping
    def _swing_start(self, leg: int) -> float:
        return 0.0 if leg == 0 else 0.5

    def _progress(self, leg: int, phase: float) -> float | None:
        """Swing progress of ``leg`` at ``phase``, or None in stance."""
        u = (phase - self._swing_start(leg)) % 1.0
        return u / self.p.swing_fraction if u < self.p.swing_fraction else None

    def nominal_feet(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """Nominal foot positions [2, 3] and yaws [2] under heading-frame ``pose``."""
        xy = np.asarray(pose[:2]) + self.p.foot_offsets @ rot2(pose[2]).T
        pos = np.concatenate([xy, np.full((2, 1), self.p.foot_height)], axis=1)
        return pos, np.full(2, pose[2])

    def reset(self, pose) -> GaitState:
        """Both feet down at their nominal spots; phase in the double support before the left swing."""
        pose = np.asarray(pose, dtype=np.float64)
        self.feet_pos, self.feet_yaw = self.nominal_feet(pose)
        self.lift_pos, self.lift_yaw = self.feet_pos.copy(), self.feet_yaw.copy()
        self.phase = 1.0 - (0.5 - self.p.swing_fraction) / 2
        self.rate = 0.0
        return self.state()

    def rate_for(self, command) -> float:
        """Phase rate (cycles/s) for a moving command, before settling rules."""
        vx, vy, w = command
        speed = np.hypot(vx, vy) + self.p.turn_radius * abs(w)
        if speed < max(self.p.deadband, 1e-9):
            return 0.0
        return float(
            np.clip(speed / self.p.step_length, self.p.min_frequency, self.p.max_frequency)
        )

    def _squared(self, pose) -> bool:
        pos, yaw = self.nominal_feet(pose)
        dpos = np.linalg.norm(self.feet_pos[:, :2] - pos[:, :2], axis=1).max()
        dyaw = np.abs(wrap_angle(self.feet_yaw - yaw)).max()
        return bool(dpos < self.p.settle_tolerance and dyaw < self.p.settle_tolerance)

    def _landing(
        self, leg: int, pose, command, rate: float, progress: float
    ) -> tuple[np.ndarray, float]:
        """Foothold of a swinging ``leg``: nominal spot under the pose at mid next stance."""
        if rate > 0:
            t_touch = (1.0 - progress) * self.p.swing_fraction / rate
            t_mid_stance = 0.5 * (1.0 - self.p.swing_fraction) / rate
        else:
            t_touch = t_mid_stance = 0.0
        future = HeadingIntegrator.integrate(pose, command, t_touch + t_mid_stance)
        pos, yaw = self.nominal_feet(future)
        target = pos[leg]
        # keep the foothold reachable: clip its offset from the nominal spot under the touchdown pose
        touch, _ = self.nominal_feet(HeadingIntegrator.integrate(pose, command, t_touch))
        off = target[:2] - touch[leg, :2]
        n = np.linalg.norm(off)
        if n > self.p.max_foot_offset:
            target = target.copy()
            target[:2] = touch[leg, :2] + off * (self.p.max_foot_offset / n)
        return target, float(yaw[leg])

    def step(self, pose, command, dt: float) -> GaitState:
        """Advance by ``dt`` seconds; ``pose`` is the heading frame at the end of the step
        and ``command`` the (clipped) body-frame command held during it."""
        pose = np.asarray(pose, dtype=np.float64)
        command = np.asarray(command, dtype=np.float64)
        rate = self.rate_for(command)
        remaining = float(dt)
        while remaining > 1e-12:
            moving = rate > 0
            swinging = any(self._progress(leg, self.phase) is not None for leg in (0, 1))
            r = (
                rate
                if moving
                else (self.p.min_frequency if swinging or not self._squared(pose) else 0.0)
            )
            self.rate = r
            if r == 0.0:
                break
            # advance at most to the next swing start/end so lift-off and touchdown are handled exactly
            events = np.array([0.0, self.p.swing_fraction, 0.5, 0.5 + self.p.swing_fraction, 1.0])
            ahead = (events - self.phase) % 1.0
            ahead[ahead < 1e-12] = 1.0
            dphase = min(r * remaining, float(ahead.min()))
            self.phase = (self.phase + dphase) % 1.0
            remaining -= dphase / r
            for leg in (0, 1):
                u = (self.phase - self._swing_start(leg)) % 1.0
                if abs(u) < 1e-9 or abs(u - 1.0) < 1e-9:  # lift-off
                    self.lift_pos[leg], self.lift_yaw[leg] = self.feet_pos[leg], self.feet_yaw[leg]
                elif abs(u - self.p.swing_fraction) < 1e-9:  # touchdown
                    self.feet_pos[leg], self.feet_yaw[leg] = self._landing(
                        leg, pose, command, r, 1.0
                    )
        # swing feet follow their arcs towards the (re-predicted) footholds
        for leg in (0, 1):
            s = self._progress(leg, self.phase)
            if s is None:
                continue
            target, yaw = self._landing(leg, pose, command, self.rate, s)
            blend = s * s * (3.0 - 2.0 * s)
            start = self.lift_pos[leg]
            self.feet_pos[leg] = start + (target - start) * blend
            self.feet_pos[leg, 2] = self.p.foot_height + self.p.step_height * np.sin(np.pi * s)
            self.feet_yaw[leg] = float(
                wrap_angle(self.lift_yaw[leg] + wrap_angle(yaw - self.lift_yaw[leg]) * blend)
            )
        return self.state()

    def state(self) -> GaitState:
        swing = np.zeros(2)
        contact = np.ones(2, dtype=bool)
        for leg in (0, 1):
            s = self._progress(leg, self.phase)
            if s is not None and s > 0.0:
                swing[leg], contact[leg] = s, False
        return GaitState(
            float(self.phase), contact, swing, self.feet_pos.copy(), self.feet_yaw.copy()
        )


# ----------------------------------------------------------------------------- leg IK


class LegIK:
    """Inverse kinematics of one leg: a serial chain of hinge joints from a root body to a foot site.

    The chain's fixed offsets (``body_pos``/``body_quat``, joint anchors and axes,
    site frame) are read once from the compiled model; forward kinematics is then a
    product of 3x3 rotations and translations in numpy, expressed in the root body's
    frame (the G1's pelvis). ``solve`` runs damped Gauss-Newton on the 6-D foot error
    (position + orientation), warm-started from the previous solution, and clips to
    the joint ranges; for a 6-joint leg and a reachable target it converges to
    sub-millimetre error in 2-4 iterations per control step.
    """

    def __init__(self, model, root_body: str, foot_site: str, q_init=None, rot_weight: float = 0.5):
        root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body)
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, foot_site)
        if root < 0:
            raise ValueError(f"LegIK: root_body {root_body!r} not in model")
        if site < 0:
            raise ValueError(f"LegIK: foot_site {foot_site!r} not in model")
        chain = []
        b = int(model.site_bodyid[site])
        while b != root:
            if b == 0:
                raise ValueError(f"LegIK: site {foot_site!r} is not below body {root_body!r}")
            chain.append(b)
            b = int(model.body_parentid[b])
        chain.reverse()
        self.links = []  # (pos, rot, joint anchor, joint axis or None)
        self.joint_ids, self.qpos_adr = [], []
        for b in chain:
            j0, nj = int(model.body_jntadr[b]), int(model.body_jntnum[b])
            if nj > 1 or (nj == 1 and int(model.jnt_type[j0]) != int(mujoco.mjtJoint.mjJNT_HINGE)):
                raise ValueError(
                    f"LegIK: body {model.body(b).name!r} must have at most one hinge joint"
                )
            joint = (
                (model.jnt_pos[j0].copy(), model.jnt_axis[j0] / np.linalg.norm(model.jnt_axis[j0]))
                if nj
                else (None, None)
            )
            if nj:
                self.joint_ids.append(j0)
                self.qpos_adr.append(int(model.jnt_qposadr[j0]))
            self.links.append((model.body_pos[b].copy(), quat_to_mat(model.body_quat[b]), *joint))
        self.site_pos = model.site_pos[site].copy()
        self.site_rot = quat_to_mat(model.site_quat[site])
        self.joint_ids = np.array(self.joint_ids)
        self.qpos_adr = np.array(self.qpos_adr)
        self.lower = model.jnt_range[self.joint_ids, 0].copy()
        self.upper = model.jnt_range[self.joint_ids, 1].copy()
        limited = model.jnt_limited[self.joint_ids].astype(bool)
        self.lower[~limited], self.upper[~limited] = -np.inf, np.inf
        # Rodrigues: R(q) = I + sin(q) K + (1 - cos(q)) K^2, with K the axis' cross-product matrix
        self._k = [
            np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            for _, _, _, a in self.links
            if a is not None
        ]
        self._k2 = [k @ k for k in self._k]
        self.rot_weight = rot_weight
        self.q = (
            np.zeros(len(self.joint_ids))
            if q_init is None
            else np.asarray(q_init, dtype=np.float64).copy()
        )

    def forward(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Foot site (pos, rot) and joint anchors [n, 3] / axes [n, 3], all in the root frame."""
        p, r = np.zeros(3), np.eye(3)
        anchors, axes = [], []
        i = 0
        for pos, rot, janchor, jaxis in self.links:
            p, r = p + r @ pos, r @ rot
            if jaxis is not None:
                a = p + r @ janchor
                rj = np.eye(3) + np.sin(q[i]) * self._k[i] + (1.0 - np.cos(q[i])) * self._k2[i]
                anchors.append(a)
                axes.append(r @ jaxis)
                p, r = a + r @ rj @ (-janchor), r @ rj
                i += 1
        return p + r @ self.site_pos, r @ self.site_rot, np.array(anchors), np.array(axes)

    def solve(
        self, target_pos, target_rot, iters: int = 20, tol: float = 1e-5, damping: float = 1e-3
    ) -> np.ndarray:
        """Joint angles putting the foot site at ``target_pos``/``target_rot`` (root frame)."""
        q = self.q.copy()
        w = np.array([1.0] * 3 + [self.rot_weight] * 3)
        for _ in range(iters):
            p, r, anchors, axes = self.forward(q)
            err = np.concatenate([target_pos - p, rotation_error(target_rot, r)]) * w
            if np.abs(err).max() < tol:
                break
            jac = np.concatenate([np.cross(axes, p - anchors).T, axes.T]) * w[:, None]
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), err)
            q = np.clip(q + np.clip(dq, -0.5, 0.5), self.lower, self.upper)
        self.q = q
        return q.copy()
