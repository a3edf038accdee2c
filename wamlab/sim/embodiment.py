"""The embodiment contract shared by the Unitree G1 robot and the human body.

Both embodiments live in one MuJoCo world built with ``mujoco.MjSpec``. The world
builder (``wamlab.sim.scene``) creates the room and objects, then asks an
embodiment to ``attach`` itself; after compilation it calls ``bind`` so the
embodiment can look up its ids. A rollout then drives it through three inputs:

* a locomotion command ``(vx, vy, yaw_rate)`` in the body's heading frame, consumed
  by the whole-body-controller abstraction (mocap pelvis + gait-animated legs);
* upper-body targets (joint positions for the robot; hand target points for the
  human, reached by IK);
* hand open/close in [0, 1] (0 open, 1 closed).

``keypoints`` returns the world-frame head pose, hands and feet: the inputs of the
unified motion representation (``wamlab.sim.motion``), computed the same way for
both bodies.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

EMBODIMENT_ROBOT = "robot"
EMBODIMENT_HUMAN = "human"


@dataclass
class Keypoints:
    """World-frame keypoints of one body at one instant (metres, rotation matrices)."""

    head_pos: np.ndarray  # [3]
    head_rot: np.ndarray  # [3, 3], columns = head x (forward), y (left), z (up) axes
    hands: np.ndarray  # [2, 3]   (left, right) palm centres
    feet: np.ndarray  # [2, 3]    (left, right) sole centres


class Embodiment(abc.ABC):
    """One body in the world. Subclasses: ``G1Robot`` (sim.robot), ``HumanBody`` (sim.human)."""

    name: str  # EMBODIMENT_ROBOT or EMBODIMENT_HUMAN
    prefix: str  # name prefix of every element this body adds to the world spec

    @abc.abstractmethod
    def attach(self, world, pos: np.ndarray, yaw: float) -> None:
        """Add this body (and its mocap pelvis, cameras, actuators) to ``world`` (MjSpec)."""

    @abc.abstractmethod
    def bind(self, model, data) -> None:
        """Resolve ids in the compiled ``model``; called once after compilation."""

    @abc.abstractmethod
    def reset(self, model, data, pos: np.ndarray, yaw: float) -> None:
        """Place the body standing at ``pos`` (x, y on the floor) facing ``yaw``; hands open."""

    @abc.abstractmethod
    def locomote(self, model, data, command: np.ndarray, dt: float) -> None:
        """Advance the whole-body controller by ``dt`` seconds under ``command`` = (vx, vy, yaw_rate)."""

    @abc.abstractmethod
    def keypoints(self, model, data) -> Keypoints:
        """World-frame head pose, hands and feet (inputs of the motion representation)."""

    @property
    @abc.abstractmethod
    def cameras(self) -> dict[str, str]:
        """Map of wamlab camera names ("head", "wrist_left", "wrist_right") to MuJoCo camera names."""
