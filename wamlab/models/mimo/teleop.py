"""MIMO's teleoperation safety criterion (§III-A, Eq. 1) and a scripted master for the sim.

Eq. 1, the overload criterion of the exoskeleton-VR system::

    Delta_Theta(t) = sum_i w(i) * | theta_m(i, t) - theta_s(i, t - 1) |

``theta_m(i, t)``: joint ``i`` of the master (exoskeleton) arm at time ``t``;
``theta_s(i, t - 1)``: the same joint of the slave (robot) at the previous step; ``w(i)``:
weights, "higher weights are allocated to more critical root joints". The exoskeleton
locks its current position when ``Delta_Theta(t) > tau_total`` (simple force feedback:
the operator feels the arm stop when the robot's arm is blocked or overloaded).

Here (no exoskeleton, no VR headset on this machine) the master is **scripted**
(:class:`ScriptedMaster`: piecewise-linear joint waypoints for the 11 upper-body joints,
plus the VR part of the command: trigger -> hand closure, joysticks -> base velocity,
grip button -> enable). :class:`TeleopDriver` turns master readings into G1 actions
(``"joint"`` mode: upper-body targets | hands | locomotion) with the lock of Eq. 1:

* each step: ``dtheta = overload(theta_m(t), theta_s(t - 1), w)`` with ``theta_s`` the
  robot's measured upper-body joints (``observation.state[:11]``);
* ``dtheta > tau_total`` -> **lock**: the exoskeleton holds its current position (the
  master angles at the lock instant), so the command sent is frozen there (the
  operator's further motion is resisted, not transmitted);
* while locked, the deviation is re-evaluated between the *held* master pose and the
  slave; the lock releases when it falls to ``release * tau_total`` (hysteresis, a
  choice: the paper does not say when the lock opens) *and* the operator's intended pose
  is back within ``tau_total`` of the held one;
* grip released -> no command is transmitted (the previous targets are kept, base stops).

An interactive keyboard/gamepad mode is not provided (no input devices here); the tests
drive the sim with scripted masters instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ScriptedMaster", "TeleopDriver", "TeleopReading", "overload", "root_weights"]

N_UPPER = 11  # torso + 2 arms x 5 joints (G1 "joint" action mode)


def overload(theta_master: Sequence[float], theta_slave_prev: Sequence[float], weights: Sequence[float]) -> float:
    """Eq. 1: ``sum_i w(i) |theta_m(i, t) - theta_s(i, t - 1)|``."""
    m = np.asarray(theta_master, np.float64)
    s = np.asarray(theta_slave_prev, np.float64)
    w = np.asarray(weights, np.float64)
    if m.shape != s.shape or m.shape != w.shape or m.ndim != 1:
        raise ValueError(f"overload: master {m.shape}, slave {s.shape} and weights {w.shape} must be equal 1-D shapes")
    if (w < 0).any():
        raise ValueError("overload: weights must be non-negative")
    return float(np.sum(w * np.abs(m - s)))


def root_weights(n_torso: int = 1, arm_joints: int = 5, arms: int = 2, decay: float = 0.7) -> np.ndarray:
    """Weights that grow towards the root: the torso 1, each arm ``decay**j`` for joint ``j``
    counted from the shoulder (shoulder pitch 1, ..., wrist ``decay**(arm_joints - 1)``),
    normalised to sum to 1. Order: torso, left arm, right arm (G1's action order)."""
    arm = decay ** np.arange(arm_joints)
    w = np.concatenate([np.ones(n_torso)] + [arm] * arms)
    return w / w.sum()


@dataclass
class TeleopReading:
    """One reading of the master devices: exoskeleton joints and the VR controllers."""

    joints: np.ndarray  # [11] upper-body joint angles (rad)
    trigger: np.ndarray = field(default_factory=lambda: np.zeros(2))  # hand closure, [0, 1] per hand
    joystick: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (vx, vy, yaw rate)
    grip: bool = True  # the safety-enable switch


class ScriptedMaster:
    """A master trajectory: joint waypoints ``[(step, angles[11]), ...]`` linearly interpolated
    (held after the last one); trigger and joystick likewise piecewise constant from
    ``[(step, value), ...]``."""

    def __init__(self, waypoints: Sequence[tuple[int, Sequence[float]]],
                 trigger: Sequence[tuple[int, Sequence[float]]] = (),
                 joystick: Sequence[tuple[int, Sequence[float]]] = (),
                 grip_off: Sequence[tuple[int, int]] = ()) -> None:
        if not waypoints:
            raise ValueError("ScriptedMaster needs at least one waypoint")
        steps = [int(s) for s, _ in waypoints]
        if steps != sorted(steps):
            raise ValueError("ScriptedMaster: waypoint steps must be increasing")
        self.steps = np.asarray(steps, np.float64)
        self.angles = np.stack([np.asarray(a, np.float64) for _, a in waypoints])
        self.trigger, self.joystick, self.grip_off = list(trigger), list(joystick), list(grip_off)

    @staticmethod
    def _held(schedule, t: int, default: np.ndarray) -> np.ndarray:
        out = default
        for s, v in schedule:
            if t >= s:
                out = np.asarray(v, np.float64)
        return out

    def __call__(self, t: int) -> TeleopReading:
        joints = np.array([np.interp(t, self.steps, self.angles[:, i]) for i in range(self.angles.shape[1])])
        grip = not any(a <= t < b for a, b in self.grip_off)
        return TeleopReading(joints, self._held(self.trigger, t, np.zeros(2)),
                             self._held(self.joystick, t, np.zeros(3)), grip)


class TeleopDriver:
    """Master readings -> G1 ``"joint"`` actions with the Eq. 1 overload lock.

    Args:
        tau_total: the safety threshold on ``Delta_Theta``.
        weights: ``w(i)`` (default :func:`root_weights`).
        release: the lock opens when the held pose's deviation falls to ``release * tau_total``.
    """

    def __init__(self, tau_total: float, weights: Sequence[float] | None = None, release: float = 0.5) -> None:
        if not tau_total > 0:
            raise ValueError(f"TeleopDriver: tau_total must be > 0, got {tau_total!r}")
        self.tau = float(tau_total)
        self.weights = np.asarray(root_weights() if weights is None else weights, np.float64)
        self.release = float(release)
        self.reset()

    def reset(self) -> None:
        self.locked = False
        self.held: np.ndarray | None = None
        self.last_targets: np.ndarray | None = None
        self.history: list[dict] = []

    def action(self, reading: TeleopReading, slave_prev: Sequence[float]) -> np.ndarray:
        """The 16-d action for this step given the slave's joints at the previous step."""
        slave = np.asarray(slave_prev, np.float64)[:N_UPPER]
        intended = np.asarray(reading.joints, np.float64)
        d_intended = overload(intended, slave, self.weights)
        if not self.locked and d_intended > self.tau:
            self.locked = True  # the exoskeleton locks its current position
            self.held = intended.copy()
        if self.locked:
            d_held = overload(self.held, slave, self.weights)
            back = overload(intended, self.held, self.weights) <= self.tau
            if d_held <= self.release * self.tau and back:
                self.locked = False
        targets = self.held if self.locked else intended
        if not reading.grip:  # safety switch open: nothing is transmitted
            targets = self.last_targets if self.last_targets is not None else slave
            base = np.zeros(3)
        else:
            base = np.asarray(reading.joystick, np.float64)
        self.last_targets = np.asarray(targets, np.float64).copy()
        self.history.append({"delta_theta": d_intended, "locked": self.locked})
        return np.concatenate([self.last_targets, np.clip(reading.trigger, 0, 1), base]).astype(np.float32)

    def run(self, env, master: ScriptedMaster, steps: int, seed: int = 0) -> list[dict]:
        """Drive ``env`` (a :class:`~wamlab.sim.env.WamEnv` in ``"joint"`` mode) for ``steps``
        steps; returns per step ``delta_theta``, ``locked`` and the slave's joints."""
        self.reset()
        obs, _ = env.reset(seed=seed)
        out = []
        for t in range(steps):
            slave = np.asarray(obs["state"], np.float64)[:N_UPPER]
            act = self.action(master(t), slave)
            obs, _, term, trunc, info = env.step(act)
            out.append({**self.history[-1], "slave": slave, "command": act[:N_UPPER].copy()})
            if term or trunc or info.get("error"):
                break
        return out
