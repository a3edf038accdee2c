"""The kitchen-like world, built with ``mujoco.MjSpec``.

One room holds every fixture and object the five papers' tasks need:

* RISE (§V-B): a table with an apple, a bottle, a cup and a can; a sink (a recessed
  basin in a counter) and a trash bin (open-top container) as placement goals.
* MIMO (§IV-B): white and black boxes, a black storage bin (Box Stowing), a turnover
  container "tote" (Box Transport, through a doorway to a second table), two colour
  coded sorting bins (Object Sorting) and a cart holding the second white box.
* FLOMO / LaST tabletop tasks: a bowl (put-in-bowl), a low cabinet with a real hinge
  (close the door), a block and a "mark" region (push / pull to the mark), and two
  unseen objects (banana, highlighter) for object-OOD evaluation.

Layout (world frame: x forward from the robot's default start, y left, z up, floor
at z = 0, metres)::

          y
          ^      counter+sink (1.25, 2.0)
          |   trash bin (1.05, 1.15)                      |
     bin_white (-0.1, 1.6)                                 |  table_b (4.0, 0)
   cart (-1.4, 0.9)                                     doorway
     start (-0.5, 0) ->   table_a (1.25, 0)      partition x = 2.6
                          cabinet (1.25, -1.4)             |
     bin_black (-0.1, -1.6)                                |
          +-------------------------------------------------------> x

Heights are chosen for the Unitree G1 (about 1.3 m tall; standing in this world its
pelvis is at 0.70 m, shoulders at 0.96 m, head camera at 1.20 m, arm reach about
0.45 m): tables and cart 0.72 m, counter 0.78 m with a 0.15 m deep basin near its front
edge, cabinet top 0.72 m (door handle at 0.57 m), trash bin rim 0.50 m, sorting-bin
rims 0.61 m (on pedestals). From its ``STAND_POSES`` the G1's palm reaches (position
IK, arms only) the front row of table_a (objects 16 cm behind the edge), the near half
of the basin, the trash and bin openings, the cart's box and the door handle. The
1.6 m human reaches the same points by bending its spine (``wamlab.sim.human``).

Names (everything is addressable by name in the compiled model):

* bodies: fixtures ``table_a table_b counter trash_bin cabinet cabinet/door cart
  bin_white bin_black partition``; objects ``apple bottle cup can white_box
  white_box_2 black_box storage_bin tote bowl block`` (+ OOD ``banana highlighter``),
  each with a free joint ``<name>/free``; distractors ``distractor/<i>``.
* region sites (boxes, render group 4, used by ``object_in_region``): supports
  ``region/table_a region/table_b region/cart``; containers ``region/sink region/trash
  region/bin_white region/bin_black region/cabinet`` (static) and ``region/bowl
  region/storage_bin region/tote`` (moving with their object); ``region/mark`` (push /
  pull goal on table_a, drawn by the geom ``mark``); ``region/doorway``; and
  ``region/stand_<fixture>`` floor areas where a body stands to work at a fixture (see
  ``STAND_POSES``).
* grasp sites: ``grasp/cabinet_handle grasp/tote_left grasp/tote_right
  grasp/storage_bin``.
* joint ``cabinet/hinge`` (0 = closed, positive opens towards -x, up to 110 deg).
* cameras ``cam/overview cam/table_a_front``; lights ``light/main light/table
  light/fill``; geoms ``floor ceiling wall/<side>``.

Randomisation comes in two kinds: build-time (``add_distractors``, object choice and
placement in ``SceneConfig``) and run-time on the compiled model (``randomize_colors``,
``randomize_background``, ``randomize_lighting``; undo with ``restore_appearance``).
All take an ``np.random.Generator`` and no global state: the same generator state
gives the same world.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from wamlab.sim.embodiment import Embodiment

# --------------------------------------------------------------------------------------
# Dimensions and layout (metres, radians)

TABLE_HEIGHT = 0.72
COUNTER_HEIGHT = 0.78
SINK_DEPTH = 0.15
TRASH_HEIGHT = 0.50
SORT_BIN_RIM = 0.61
ROOM_X = (-2.0, 6.5)
ROOM_Y = (-3.0, 3.0)
ROOM_HEIGHT = 2.6
PARTITION_X = 2.6
DOORWAY_HALF_WIDTH = 0.5

ROBOT_START = (-0.5, 0.0)  # default (x, y) of the embodiment; yaw 0 faces table_a
DOOR_OPEN_MAX = math.radians(110.0)
DOOR_CLOSED_TOL = math.radians(5.0)  # door_closed(): angle below this counts as shut

# fixture name -> (x, y, yaw) of its body origin on the floor
LAYOUT: dict[str, tuple[float, float, float]] = {
    "table_a": (1.25, 0.0, 0.0),
    "table_b": (4.0, 0.0, 0.0),
    "counter": (1.25, 2.0, 0.0),
    "trash_bin": (1.05, 1.15, 0.0),
    "cabinet": (1.25, -1.4, 0.0),
    "cart": (-1.4, 0.9, 0.0),
    "bin_white": (-0.1, 1.6, 0.0),
    "bin_black": (-0.1, -1.6, 0.0),
    "partition": (PARTITION_X, 0.0, 0.0),
}
ALL_FIXTURES: tuple[str, ...] = tuple(LAYOUT)

# Where a body stands (x, y, yaw) to work at a fixture; region/stand_<name> is a
# 0.3 x 0.5 m floor box around it.
STAND_POSES: dict[str, tuple[float, float, float]] = {
    "table_a": (0.65, 0.0, 0.0),
    "table_b": (3.40, 0.0, 0.0),
    "counter": (0.80, 2.0, 0.0),
    "trash_bin": (0.68, 1.15, 0.0),
    "cabinet": (0.45, -1.30, 0.0),  # beside the open door's sweep (radius 0.6 m about (1.02, -1.7))
    "cart": (-0.80, 0.9, math.pi),
    "bin_white": (-0.1, 1.20, 0.5 * math.pi),
    "bin_black": (-0.1, -1.20, -0.5 * math.pi),
}

# Support surfaces for objects: name -> (fixture, local centre x, y, top z, half x, half y)
SUPPORTS: dict[str, tuple[str, float, float, float, float, float]] = {
    "table_a": ("table_a", 0.0, 0.0, TABLE_HEIGHT, 0.40, 0.80),
    "table_b": ("table_b", 0.0, 0.0, TABLE_HEIGHT, 0.40, 0.80),
    "cart": ("cart", 0.0, 0.0, TABLE_HEIGHT, 0.30, 0.40),
    "cabinet_top": ("cabinet", 0.0, 0.0, TABLE_HEIGHT, 0.22, 0.30),
}

# Objects: name -> half height (so the origin sits at surface + half height)
OBJECT_HALF_HEIGHT: dict[str, float] = {
    "apple": 0.040,
    "bottle": 0.090,
    "cup": 0.050,
    "can": 0.060,
    "white_box": 0.040,
    "white_box_2": 0.040,
    "black_box": 0.040,
    "storage_bin": 0.070,
    "tote": 0.090,
    "bowl": 0.025,
    "block": 0.030,
    "banana": 0.018,
    "highlighter": 0.010,
}
DEFAULT_OBJECTS: tuple[str, ...] = (
    "apple",
    "bottle",
    "cup",
    "can",
    "white_box",
    "white_box_2",
    "black_box",
    "storage_bin",
    "tote",
    "bowl",
    "block",
)
OOD_OBJECTS: tuple[str, ...] = ("banana", "highlighter")
ALL_OBJECTS: tuple[str, ...] = DEFAULT_OBJECTS + OOD_OBJECTS
RISE_OBJECTS: tuple[str, ...] = ("apple", "bottle", "cup")  # RISE sim target categories

# Default placement: object -> (support, dx, dy, yaw) relative to the support centre.
# table_a's front edge is at x = 0.85 (dx = -0.40).
DEFAULT_PLACEMENT: dict[str, tuple[str, float, float, float]] = {
    "apple": ("table_a", -0.24, 0.10, 0.0),
    "bottle": ("table_a", -0.24, -0.10, 0.0),
    "cup": ("table_a", -0.24, 0.30, 0.0),
    "can": ("table_a", -0.24, -0.30, 0.0),
    "bowl": ("table_a", -0.24, 0.50, 0.0),
    "block": ("table_a", -0.30, -0.50, 0.0),
    "white_box": ("table_a", -0.12, 0.12, 0.0),
    "black_box": ("table_a", -0.12, -0.12, 0.0),
    "storage_bin": ("table_a", 0.22, 0.45, 0.0),
    "tote": ("table_a", 0.20, -0.45, 0.0),
    "white_box_2": ("cart", 0.18, 0.0, 0.0),
    "banana": ("table_a", -0.10, 0.40, 0.5 * math.pi),
    "highlighter": ("table_a", -0.10, -0.40, 0.5 * math.pi),
}
MARK_OFFSET = (-0.15, -0.50)  # region/mark on table_a: 15 cm behind the block (push it there)

# Objects whose colour is part of the task (sorting by colour): only jittered slightly.
SEMANTIC_COLORS: dict[str, str] = {
    "white_box": "white",
    "white_box_2": "white",
    "black_box": "black",
    "storage_bin": "black",
    "bin_white": "white",
    "bin_black": "black",
}


@dataclass(frozen=True)
class TextureStyle:
    """A builtin MuJoCo texture (floor / wall backgrounds)."""

    builtin: mujoco.mjtBuiltin
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float]
    mark: mujoco.mjtMark = mujoco.mjtMark.mjMARK_NONE
    markrgb: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random: float = 0.0


_CHECKER, _FLAT, _GRADIENT = (
    mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
    mujoco.mjtBuiltin.mjBUILTIN_FLAT,
    mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
)
_EDGE, _RANDOM = mujoco.mjtMark.mjMARK_EDGE, mujoco.mjtMark.mjMARK_RANDOM
FLOOR_STYLES = (
    TextureStyle(_CHECKER, (0.55, 0.42, 0.30), (0.47, 0.35, 0.24), _EDGE, (0.3, 0.22, 0.15)),
    TextureStyle(_CHECKER, (0.75, 0.75, 0.72), (0.60, 0.60, 0.58), _EDGE, (0.4, 0.4, 0.4)),
    TextureStyle(_FLAT, (0.35, 0.38, 0.42), (0.35, 0.38, 0.42), _RANDOM, (0.5, 0.5, 0.5), 0.05),
    TextureStyle(_GRADIENT, (0.62, 0.55, 0.45), (0.30, 0.25, 0.20)),
)
WALL_STYLES = (
    TextureStyle(_FLAT, (0.85, 0.83, 0.78), (0.85, 0.83, 0.78)),
    TextureStyle(_CHECKER, (0.80, 0.85, 0.88), (0.70, 0.76, 0.80), _EDGE, (0.6, 0.6, 0.6)),
    TextureStyle(_FLAT, (0.55, 0.65, 0.55), (0.55, 0.65, 0.55), _RANDOM, (0.7, 0.7, 0.7), 0.02),
)

# Colours (rgba) of fixtures and objects before randomisation.
COLORS: dict[str, tuple[float, float, float, float]] = {
    "table_a": (0.62, 0.45, 0.30, 1),
    "table_b": (0.55, 0.40, 0.28, 1),
    "legs": (0.25, 0.25, 0.27, 1),
    "counter": (0.85, 0.85, 0.82, 1),
    "steel": (0.65, 0.67, 0.70, 1),
    "trash_bin": (0.20, 0.22, 0.25, 1),
    "cabinet": (0.78, 0.72, 0.62, 1),
    "cabinet_door": (0.70, 0.60, 0.48, 1),
    "handle": (0.30, 0.30, 0.32, 1),
    "cart": (0.30, 0.45, 0.65, 1),
    "bin_white": (0.93, 0.93, 0.92, 1),
    "bin_black": (0.08, 0.08, 0.09, 1),
    "pedestal": (0.45, 0.45, 0.48, 1),
    "partition": (0.80, 0.78, 0.74, 1),
    "ceiling": (0.90, 0.90, 0.90, 1),
    "mark": (0.90, 0.10, 0.10, 1),
    "apple": (0.80, 0.08, 0.08, 1),
    "bottle": (0.15, 0.55, 0.30, 1),
    "cup": (0.20, 0.45, 0.85, 1),
    "can": (0.85, 0.75, 0.15, 1),
    "white_box": (0.95, 0.95, 0.93, 1),
    "white_box_2": (0.95, 0.95, 0.93, 1),
    "black_box": (0.07, 0.07, 0.08, 1),
    "storage_bin": (0.10, 0.10, 0.11, 1),
    "tote": (0.25, 0.40, 0.60, 1),
    "bowl": (0.90, 0.55, 0.45, 1),
    "block": (0.72, 0.55, 0.35, 1),
    "banana": (0.95, 0.85, 0.20, 1),
    "highlighter": (0.90, 0.95, 0.15, 1),
}


# --------------------------------------------------------------------------------------
# Configuration and handles


@dataclass
class SceneConfig:
    """What goes into the world and how it starts.

    fixtures: fixture names from ``ALL_FIXTURES`` (the room itself is always built).
    objects: object names from ``ALL_OBJECTS`` (each gets a free joint).
    placements: per-object override ``name -> (support, dx, dy, yaw)`` of
        ``DEFAULT_PLACEMENT`` (support from ``SUPPORTS``; dx, dy from its centre).
    door_angle: initial cabinet door angle (rad, 0 = closed); FLOMO's Close Cabinet
        starts open, e.g. 1.2.
    n_distractors / distractor_seed / distractor_support: build-time distractors
        (random primitives) via ``add_distractors``; seed None means 0.
    floor_style / wall_style: initial background (index into FLOOR_STYLES / WALL_STYLES);
        all styles are compiled in, so ``randomize_background`` switches at run time.
    timestep: physics step (s).
    """

    fixtures: tuple[str, ...] = ALL_FIXTURES
    objects: tuple[str, ...] = DEFAULT_OBJECTS
    placements: dict[str, tuple[str, float, float, float]] = field(default_factory=dict)
    door_angle: float = 0.0
    n_distractors: int = 0
    distractor_seed: int | None = None
    distractor_support: str = "table_a"
    floor_style: int = 0
    wall_style: int = 0
    timestep: float = 0.002

    def validate(self) -> None:
        """Raise ValueError naming any unknown fixture, object, support or style."""
        for f in self.fixtures:
            if f not in LAYOUT:
                raise ValueError(f"unknown fixture {f!r}; known: {sorted(LAYOUT)}")
        for o in self.objects:
            if o not in OBJECT_HALF_HEIGHT:
                raise ValueError(f"unknown object {o!r}; known: {list(ALL_OBJECTS)}")
        for o, p in self.placements.items():
            if o not in OBJECT_HALF_HEIGHT:
                raise ValueError(f"placement for unknown object {o!r}; known: {list(ALL_OBJECTS)}")
            if len(p) != 4:
                raise ValueError(f"placement of {o!r} must be (support, dx, dy, yaw), got {p!r}")
        for o in self.objects:
            support = self.placement(o)[0]
            if support not in SUPPORTS:
                raise ValueError(
                    f"object {o!r}: unknown support {support!r}; known: {sorted(SUPPORTS)}"
                )
            if SUPPORTS[support][0] not in self.fixtures:
                raise ValueError(
                    f"object {o!r} sits on {support!r}, but fixture {SUPPORTS[support][0]!r} "
                    f"is not in config.fixtures"
                )
        if self.n_distractors and self.distractor_support in SUPPORTS:
            if SUPPORTS[self.distractor_support][0] not in self.fixtures:
                raise ValueError(
                    f"distractor_support {self.distractor_support!r} needs fixture "
                    f"{SUPPORTS[self.distractor_support][0]!r} in config.fixtures"
                )
        if self.n_distractors and self.distractor_support not in SUPPORTS:
            raise ValueError(
                f"unknown distractor_support {self.distractor_support!r}; known: {sorted(SUPPORTS)}"
            )
        if not 0 <= self.floor_style < len(FLOOR_STYLES):
            raise ValueError(
                f"floor_style must be in [0, {len(FLOOR_STYLES)}), got {self.floor_style}"
            )
        if not 0 <= self.wall_style < len(WALL_STYLES):
            raise ValueError(
                f"wall_style must be in [0, {len(WALL_STYLES)}), got {self.wall_style}"
            )
        if not 0.0 <= self.door_angle <= DOOR_OPEN_MAX:
            raise ValueError(
                f"door_angle must be in [0, {DOOR_OPEN_MAX:.3f}] rad, got {self.door_angle}"
            )

    def placement(self, name: str) -> tuple[str, float, float, float]:
        """(support, dx, dy, yaw) of object ``name``: the override or the default."""
        return self.placements.get(name, DEFAULT_PLACEMENT[name])


@dataclass
class WorldHandles:
    """Ids in the compiled model, plus appearance defaults for the randomisers."""

    config: SceneConfig
    objects: dict[str, int]  # object / distractor name -> body id
    object_qpos: dict[str, int]  # name -> qpos address of its free joint (7 values)
    object_dof: dict[str, int]  # name -> dof address of its free joint (6 values)
    fixtures: dict[str, int]  # fixture name -> body id
    regions: dict[str, int]  # region name without "region/" -> site id
    lights: dict[str, int]  # light name -> id
    cameras: dict[str, int]  # camera name -> id (scene cameras only)
    door_joint: int  # cabinet hinge joint id (-1 without a cabinet)
    door_qpos: int  # its qpos address (-1 without a cabinet)
    floor_geom: int
    wall_geoms: list[int]
    floor_materials: list[int]  # one per FLOOR_STYLES entry
    wall_materials: list[int]  # one per WALL_STYLES entry
    object_materials: dict[str, int]  # object / fixture colour name -> material id
    distractors: list[str]
    defaults: dict[str, np.ndarray]  # appearance arrays at compile time
    robot_pos: np.ndarray
    robot_yaw: float


# --------------------------------------------------------------------------------------
# Small geometry helpers


def yaw_quat(yaw: float) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation by ``yaw`` about +z."""
    return np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)])


def _euler_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    q = np.zeros(4)
    mat = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    mujoco.mju_mat2Quat(q, mat.ravel())
    return q


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def look_at_quat(eye: Sequence[float], target: Sequence[float]) -> np.ndarray:
    """Quaternion of a MuJoCo camera at ``eye`` looking at ``target`` with world z up."""
    fwd = np.asarray(target, float) - np.asarray(eye, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    mat = np.stack([right, up, -fwd], axis=1)  # columns: camera x, y, z (looks along -z)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.ravel())
    return q


class _Builder:
    """Adds primitives and materials to a spec with consistent naming."""

    def __init__(self, spec: mujoco.MjSpec):
        self.spec = spec

    def material(
        self,
        name: str,
        rgba,
        texture: str | None = None,
        repeat=(1, 1),
        uniform=False,
        specular=0.2,
        shininess=0.2,
    ) -> str:
        mat = self.spec.add_material(
            name=name, rgba=list(rgba), specular=specular, shininess=shininess
        )
        if texture is not None:
            mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture
            mat.texrepeat = list(repeat)
            mat.texuniform = uniform
        return name

    def texture(self, name: str, style: TextureStyle, size: int = 64) -> str:
        self.spec.add_texture(
            name=name,
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=style.builtin,
            width=size,
            height=size,
            rgb1=list(style.rgb1),
            rgb2=list(style.rgb2),
            mark=style.mark,
            markrgb=list(style.markrgb),
            random=style.random,
        )
        return name

    @staticmethod
    def box(body, name: str, pos, half, material: str, quat=None, **kw):
        g = body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(half),
            material=material,
            **kw,
        )
        if quat is not None:
            g.quat = list(quat)
        return g

    @staticmethod
    def cylinder(
        body, name: str, pos, radius: float, half_len: float, material: str, quat=None, **kw
    ):
        g = body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            pos=list(pos),
            size=[radius, half_len, 0],
            material=material,
            **kw,
        )
        if quat is not None:
            g.quat = list(quat)
        return g

    @staticmethod
    def region(body, name: str, pos, half):
        """A box site used by object_in_region (hidden: render group 4)."""
        return body.add_site(
            name=f"region/{name}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=list(pos),
            size=list(half),
            group=4,
            rgba=[0.1, 0.9, 0.2, 0.25],
        )

    def open_box(self, body, prefix: str, centre, outer_half, wall: float, material: str, **kw):
        """Open-top container: a floor and four walls inside ``outer_half`` around ``centre``.

        Returns the interior as (centre, half extents), from the floor's top to the rim.
        """
        cx, cy, cz = centre
        ox, oy, oz = outer_half
        self.box(
            body,
            f"{prefix}/floor",
            (cx, cy, cz - oz + wall / 2),
            (ox, oy, wall / 2),
            material,
            **kw,
        )
        hz, zc = oz - wall / 2, cz + wall / 2
        for s, side in ((1, "px"), (-1, "nx")):
            self.box(
                body,
                f"{prefix}/wall_{side}",
                (cx + s * (ox - wall / 2), cy, zc),
                (wall / 2, oy, hz),
                material,
                **kw,
            )
        for s, side in ((1, "py"), (-1, "ny")):
            self.box(
                body,
                f"{prefix}/wall_{side}",
                (cx, cy + s * (oy - wall / 2), zc),
                (ox - wall, wall / 2, hz),
                material,
                **kw,
            )
        return (cx, cy, zc), (ox - wall, oy - wall, hz)


# --------------------------------------------------------------------------------------
# Room and fixtures


def _add_room(b: _Builder, config: SceneConfig) -> None:
    spec = b.spec
    for i, style in enumerate(FLOOR_STYLES):
        b.texture(f"tex/floor/{i}", style, size=128)
        b.material(
            f"mat/floor/{i}",
            (1, 1, 1, 1),
            texture=f"tex/floor/{i}",
            repeat=(2, 2),
            uniform=True,
            specular=0.1,
        )
    for i, style in enumerate(WALL_STYLES):
        b.texture(f"tex/wall/{i}", style, size=64)
        b.material(
            f"mat/wall/{i}",
            (1, 1, 1, 1),
            texture=f"tex/wall/{i}",
            repeat=(1, 1),
            uniform=True,
            specular=0.0,
        )
    b.material("mat/ceiling", COLORS["ceiling"], specular=0.0)

    (x0, x1), (y0, y1) = ROOM_X, ROOM_Y
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    hx, hy = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
    wb = spec.worldbody
    wb.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[cx, cy, 0],
        size=[hx, hy, 1.0],
        material=f"mat/floor/{config.floor_style}",
    )
    wb.add_geom(
        name="ceiling",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[cx, cy, ROOM_HEIGHT],
        quat=[0, 1, 0, 0],
        size=[hx, hy, 2.0],
        material="mat/ceiling",
        contype=0,
        conaffinity=0,
    )
    t, h = 0.05, 0.5 * ROOM_HEIGHT
    wall = f"mat/wall/{config.wall_style}"
    b.box(wb, "wall/north", (cx, y1 + t, h), (hx + 2 * t, t, h), wall)
    b.box(wb, "wall/south", (cx, y0 - t, h), (hx + 2 * t, t, h), wall)
    b.box(wb, "wall/west", (x0 - t, cy, h), (t, hy, h), wall)
    b.box(wb, "wall/east", (x1 + t, cy, h), (t, hy, h), wall)

    # Lights: a soft directional key light, a spot over the main table, a fill spot.
    wb.add_light(
        name="light/main",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[1.5, 0.0, 2.5],
        dir=[0.3, 0.2, -1.0],
        diffuse=[0.55, 0.55, 0.52],
        ambient=[0.25, 0.25, 0.25],
        specular=[0.1, 0.1, 0.1],
        castshadow=False,
    )
    wb.add_light(
        name="light/table",
        type=mujoco.mjtLightType.mjLIGHT_SPOT,
        pos=[1.0, 0.5, 2.4],
        dir=[0.1, -0.2, -1.0],
        diffuse=[0.45, 0.43, 0.40],
        specular=[0.1, 0.1, 0.1],
        cutoff=60.0,
        exponent=2.0,
        castshadow=False,
    )
    wb.add_light(
        name="light/fill",
        type=mujoco.mjtLightType.mjLIGHT_SPOT,
        pos=[-1.5, -2.0, 2.4],
        dir=[1.0, 1.0, -1.0],
        diffuse=[0.25, 0.25, 0.28],
        specular=[0.0, 0.0, 0.0],
        cutoff=70.0,
        exponent=1.0,
        castshadow=False,
    )

    # Scene cameras (fixed). The embodiments bring their own head / wrist cameras.
    eye, target = (-1.8, -2.6, 2.3), (1.2, 0.3, 0.6)
    wb.add_camera(name="cam/overview", pos=list(eye), quat=list(look_at_quat(eye, target)), fovy=70)
    eye, target = (2.3, 0.0, 1.45), (0.9, 0.0, 0.85)
    wb.add_camera(
        name="cam/table_a_front", pos=list(eye), quat=list(look_at_quat(eye, target)), fovy=60
    )


def _fixture_body(spec: mujoco.MjSpec, name: str):
    x, y, yaw = LAYOUT[name]
    return spec.worldbody.add_body(name=name, pos=[x, y, 0.0], quat=list(yaw_quat(yaw)))


def _add_table(b: _Builder, name: str, hx: float = 0.40, hy: float = 0.80) -> None:
    body = _fixture_body(b.spec, name)
    top = b.material(f"mat/{name}", COLORS[name])
    legs = "mat/legs"
    H, th = TABLE_HEIGHT, 0.02
    b.box(body, f"{name}/top", (0, 0, H - th), (hx, hy, th), top)
    lh = 0.5 * (H - 2 * th)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.box(
            body,
            f"{name}/leg{i}",
            (sx * (hx - 0.05), sy * (hy - 0.05), lh),
            (0.025, 0.025, lh),
            legs,
        )
    b.region(body, name, (0, 0, H + 0.10), (hx, hy, 0.10))


def _add_cart(b: _Builder) -> None:
    body = _fixture_body(b.spec, "cart")
    mat = b.material("mat/cart", COLORS["cart"])
    hx, hy, H = 0.30, 0.40, TABLE_HEIGHT
    b.box(body, "cart/top", (0, 0, H - 0.015), (hx, hy, 0.015), mat)
    b.box(body, "cart/shelf", (0, 0, 0.25), (hx, hy, 0.012), mat)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.box(
            body,
            f"cart/post{i}",
            (sx * (hx - 0.02), sy * (hy - 0.02), 0.5 * (H - 0.03) + 0.04),
            (0.015, 0.015, 0.5 * (H - 0.03) - 0.04),
            "mat/legs",
        )
        b.cylinder(
            body,
            f"cart/wheel{i}",
            (sx * (hx - 0.02), sy * (hy - 0.02), 0.04),
            0.04,
            0.012,
            "mat/legs",
            quat=_euler_quat(0.5 * math.pi, 0, 0),
        )
    # push handle on the far (-x) side
    b.box(body, "cart/handle", (-hx - 0.02, 0, H + 0.18), (0.012, hy - 0.05, 0.012), "mat/legs")
    for s in (1, -1):
        b.box(
            body,
            f"cart/handle_post{'lr'[s < 0]}",
            (-hx - 0.02, s * (hy - 0.05), H + 0.09),
            (0.012, 0.012, 0.09),
            "mat/legs",
        )
    b.region(body, "cart", (0, 0, H + 0.10), (hx, hy, 0.10))


def _add_counter(b: _Builder) -> None:
    """Counter with a sink: a basin recessed SINK_DEPTH below the top, near the front edge."""
    body = _fixture_body(b.spec, "counter")
    mat = b.material("mat/counter", COLORS["counter"])
    steel = b.material("mat/steel", COLORS["steel"], specular=0.6, shininess=0.6)
    dx, hy, H = 0.25, 0.50, COUNTER_HEIGHT  # half depth, half width, height
    bx, by, cx = 0.14, 0.22, -0.05  # basin half extents and centre (x) in the counter frame
    front, back = cx - bx, cx + bx  # basin edges along x
    floor_z = H - SINK_DEPTH
    b.box(
        body, "counter/base", (0, 0, 0.5 * (floor_z - 0.01)), (dx, hy, 0.5 * (floor_z - 0.01)), mat
    )
    b.box(body, "counter/basin_floor", (cx, 0, floor_z - 0.005), (bx, by, 0.005), steel)
    zc, hz = 0.5 * (floor_z - 0.01 + H), 0.5 * (H - floor_z + 0.01)
    b.box(
        body, "counter/top_front", (0.5 * (-dx + front), 0, zc), (0.5 * (front + dx), hy, hz), mat
    )
    b.box(body, "counter/top_back", (0.5 * (back + dx), 0, zc), (0.5 * (dx - back), hy, hz), mat)
    b.box(body, "counter/top_left", (cx, 0.5 * (hy + by), zc), (bx, 0.5 * (hy - by), hz), mat)
    b.box(body, "counter/top_right", (cx, -0.5 * (hy + by), zc), (bx, 0.5 * (hy - by), hz), mat)
    # faucet (decoration, no collisions)
    nc = {"contype": 0, "conaffinity": 0}
    b.cylinder(body, "counter/faucet", (back + 0.05, 0, H + 0.12), 0.012, 0.12, steel, **nc)
    b.cylinder(
        body,
        "counter/spout",
        (back - 0.01, 0, H + 0.23),
        0.01,
        0.06,
        steel,
        quat=_euler_quat(0, 0.5 * math.pi, 0),
        **nc,
    )
    b.region(body, "sink", (cx, 0, 0.5 * (floor_z + H)), (bx, by, 0.5 * SINK_DEPTH))


def _add_trash_bin(b: _Builder) -> None:
    body = _fixture_body(b.spec, "trash_bin")
    mat = b.material("mat/trash_bin", COLORS["trash_bin"])
    c, half = b.open_box(
        body, "trash_bin", (0, 0, 0.5 * TRASH_HEIGHT), (0.18, 0.18, 0.5 * TRASH_HEIGHT), 0.015, mat
    )
    b.region(body, "trash", c, half)


def _add_sort_bin(b: _Builder, name: str) -> None:
    """A colour-coded sorting bin on a pedestal (MIMO Object Sorting)."""
    body = _fixture_body(b.spec, name)
    mat = b.material(f"mat/{name}", COLORS[name])
    ped = b.material(f"mat/{name}_pedestal", COLORS["pedestal"])
    ped_h, bin_h = 0.45, SORT_BIN_RIM - 0.45
    b.box(body, f"{name}/pedestal", (0, 0, 0.5 * ped_h), (0.20, 0.24, 0.5 * ped_h), ped)
    c, half = b.open_box(
        body, name, (0, 0, ped_h + 0.5 * bin_h), (0.18, 0.22, 0.5 * bin_h), 0.01, mat
    )
    b.region(body, name, c, half)


def _add_cabinet(b: _Builder, door_damping: float = 1.0) -> None:
    """Low cabinet, open face towards -x, one door on a real hinge at its -y edge."""
    body = _fixture_body(b.spec, "cabinet")
    mat = b.material("mat/cabinet", COLORS["cabinet"])
    dmat = b.material("mat/cabinet_door", COLORS["cabinet_door"])
    hmat = b.material("mat/handle", COLORS["handle"], specular=0.5)
    dx, hy, H, t = 0.22, 0.30, TABLE_HEIGHT, 0.02
    b.box(body, "cabinet/back", (dx - t / 2, 0, H / 2), (t / 2, hy, H / 2), mat)
    for s, side in ((1, "left"), (-1, "right")):
        b.box(body, f"cabinet/{side}", (0, s * (hy - t / 2), H / 2), (dx, t / 2, H / 2), mat)
    b.box(body, "cabinet/top", (0, 0, H - t / 2), (dx, hy, t / 2), mat)
    b.box(body, "cabinet/bottom", (0, 0, 0.05 + t / 2), (dx, hy - t, t / 2), mat)
    b.box(body, "cabinet/plinth", (-dx + 0.03, 0, 0.025), (0.01, hy - t, 0.025), mat)
    b.box(body, "cabinet/shelf", (0, 0, 0.39), (dx - t, hy - t, t / 2), mat)
    b.region(
        body, "cabinet", (0.0, 0, 0.5 * (0.07 + H - t)), (dx - t, hy - t, 0.5 * (H - t - 0.07))
    )

    # Door: hinge axis vertical at the front-right corner; +angle swings it out to -x.
    dz0, dz1 = 0.05, H
    door = body.add_body(name="cabinet/door", pos=[-dx - 0.012, -hy, 0.5 * (dz0 + dz1)])
    door.add_joint(
        name="cabinet/hinge",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0, 0, 1],
        range=[0.0, DOOR_OPEN_MAX],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=door_damping,
        frictionloss=0.05,
        armature=0.02,
        solref_limit=[0.005, 1.0],
        solimp_limit=[0.95, 0.99, 0.001, 0.5, 2.0],
    )  # a stiff stop at 0: the frame
    b.box(
        door,
        "cabinet/door_panel",
        (0, hy, 0),
        (0.01, hy - 0.003, 0.5 * (dz1 - dz0) - 0.003),
        dmat,
        density=400.0,
    )
    hz, hzc = 0.07, 0.18  # handle half length and height above the door centre (z ~ 0.57 m)
    b.box(door, "cabinet/handle_bar", (-0.045, 2 * hy - 0.07, hzc), (0.01, 0.01, hz), hmat)
    for s, tag in ((1, "top"), (-1, "bottom")):
        b.box(
            door,
            f"cabinet/handle_{tag}",
            (-0.025, 2 * hy - 0.07, hzc + s * (hz - 0.01)),
            (0.015, 0.006, 0.006),
            hmat,
        )
    door.add_site(
        name="grasp/cabinet_handle", pos=[-0.045, 2 * hy - 0.07, hzc], size=[0.01, 0, 0], group=4
    )


def _add_partition(b: _Builder) -> None:
    """Wall across the room at x = PARTITION_X with a doorway (MIMO Box Transport)."""
    body = _fixture_body(b.spec, "partition")
    mat = b.material("mat/partition", COLORS["partition"], specular=0.0)
    h = 0.5 * 2.2
    (y0, y1), w = ROOM_Y, DOORWAY_HALF_WIDTH
    b.box(body, "partition/left", (0, 0.5 * (y1 + w), h), (0.05, 0.5 * (y1 - w), h), mat)
    b.box(body, "partition/right", (0, 0.5 * (y0 - w), h), (0.05, 0.5 * (w - y0), h), mat)
    b.region(body, "doorway", (0, 0, 0.75), (0.3, w, 0.75))


def _add_stand_regions(b: _Builder, fixtures: Iterable[str]) -> None:
    for name in fixtures:
        if name not in STAND_POSES:
            continue
        x, y, yaw = STAND_POSES[name]
        site = b.region(b.spec.worldbody, f"stand_{name}", (x, y, 0.75), (0.15, 0.25, 0.75))
        site.quat = list(yaw_quat(yaw))


# --------------------------------------------------------------------------------------
# Objects


def _free_body(b: _Builder, name: str, pos, yaw: float):
    body = b.spec.worldbody.add_body(name=name, pos=list(pos), quat=list(yaw_quat(yaw)))
    body.add_freejoint(name=f"{name}/free")
    return body


def _build_object(b: _Builder, name: str, body) -> None:
    """Add the geoms of object ``name`` to ``body`` (origin at its geometric centre)."""
    mat = b.material(f"mat/{name}", COLORS[name])
    nc = {"contype": 0, "conaffinity": 0}
    if name == "apple":
        body.add_geom(
            name="apple/flesh",
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.04, 0, 0],
            material=mat,
            density=700.0,
        )
        b.cylinder(body, "apple/stem", (0, 0, 0.045), 0.004, 0.012, "mat/legs", **nc)
    elif name == "bottle":
        b.cylinder(body, "bottle/body", (0, 0, 0), 0.032, 0.09, mat, density=500.0)
        b.cylinder(body, "bottle/neck", (0, 0, 0.115), 0.014, 0.025, mat, density=500.0)
        b.cylinder(body, "bottle/cap", (0, 0, 0.145), 0.016, 0.008, "mat/legs", density=500.0)
    elif name == "can":
        b.cylinder(body, "can/body", (0, 0, 0), 0.033, 0.06, mat, density=400.0)
    elif name == "cup":  # hollow: a base and eight wall staves, plus a handle
        r, h, t = 0.04, 0.05, 0.006
        b.cylinder(body, "cup/base", (0, 0, -h + 0.004), r, 0.004, mat, density=900.0)
        w = r * math.tan(math.pi / 8) + 0.001
        for i in range(8):
            a = i * math.pi / 4
            b.box(
                body,
                f"cup/wall{i}",
                ((r - t / 2) * math.cos(a), (r - t / 2) * math.sin(a), 0.004),
                (t / 2, w, h - 0.004),
                mat,
                quat=yaw_quat(a),
                density=900.0,
            )
        b.box(body, "cup/handle", (r + 0.012, 0, 0.005), (0.006, 0.006, 0.028), mat, density=900.0)
    elif name in ("white_box", "white_box_2", "black_box"):
        b.box(body, f"{name}/shell", (0, 0, 0), (0.04, 0.06, 0.04), mat, density=250.0)
    elif name == "storage_bin":
        c, half = b.open_box(body, name, (0, 0, 0), (0.12, 0.16, 0.07), 0.008, mat, density=900.0)
        b.region(body, name, c, half)
        body.add_site(
            name="grasp/storage_bin", pos=[0, -0.16 + 0.004, 0.05], size=[0.01, 0, 0], group=4
        )
    elif name == "tote":
        c, half = b.open_box(body, name, (0, 0, 0), (0.16, 0.22, 0.09), 0.01, mat, density=400.0)
        b.region(body, name, c, half)
        for s, side in ((1, "left"), (-1, "right")):
            b.box(
                body,
                f"tote/handle_{side}",
                (0, s * 0.235, 0.06),
                (0.06, 0.015, 0.012),
                mat,
                density=400.0,
            )
            body.add_site(
                name=f"grasp/tote_{side}", pos=[0, s * 0.235, 0.06], size=[0.01, 0, 0], group=4
            )
    elif name == "bowl":
        r, h, t, n, tilt = 0.085, 0.025, 0.008, 10, math.radians(30)
        b.cylinder(body, "bowl/base", (0, 0, -h + 0.004), 0.05, 0.004, mat, density=1500.0)
        w = r * math.tan(math.pi / n) + 0.002
        rc = r - 0.5 * (h * math.tan(tilt))  # wall centres lean out by tilt
        for i in range(n):
            a = 2 * math.pi * i / n
            b.box(
                body,
                f"bowl/wall{i}",
                (rc * math.cos(a), rc * math.sin(a), 0.002),
                (t / 2, w, h / math.cos(tilt) - 0.002),
                mat,
                quat=_euler_quat(0, tilt, a),
                density=1500.0,
            )
        b.region(body, "bowl", (0, 0, 0.005), (0.06, 0.06, h + 0.01))
    elif name == "block":
        b.box(body, "block/box", (0, 0, 0), (0.03, 0.03, 0.03), mat, density=600.0)
    elif name == "banana":  # three capsule segments on a gentle arc, lying along y
        for i, a in enumerate((-0.35, 0.0, 0.35)):
            body.add_geom(
                name=f"banana/seg{i}",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[0.018, 0.04, 0],
                pos=[0.02 * (abs(a) > 0) - 0.01, 0.075 * math.sin(a), 0.0],
                quat=list(_euler_quat(0.5 * math.pi, 0, a)),
                material=mat,
                density=900.0,
            )
    elif name == "highlighter":
        body.add_geom(
            name="highlighter/body",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[0.01, 0.06, 0],
            quat=list(_euler_quat(0, 0.5 * math.pi, 0)),
            material=mat,
            density=800.0,
        )
        b.cylinder(
            body,
            "highlighter/cap",
            (0.055, 0, 0),
            0.011,
            0.018,
            "mat/legs",
            quat=_euler_quat(0, 0.5 * math.pi, 0),
            density=800.0,
        )
    else:  # pragma: no cover - guarded by SceneConfig.validate
        raise ValueError(f"unknown object {name!r}")


def support_point(support: str, dx: float, dy: float) -> np.ndarray:
    """World (x, y, z) of a point on support ``support`` offset (dx, dy) from its centre."""
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    fixture, cx, cy, top, _, _ = SUPPORTS[support]
    fx, fy, fyaw = LAYOUT[fixture]
    c, s = math.cos(fyaw), math.sin(fyaw)
    lx, ly = cx + dx, cy + dy
    return np.array([fx + c * lx - s * ly, fy + s * lx + c * ly, top])


def object_rest_pose(name: str, support: str, dx: float, dy: float, yaw: float = 0.0) -> np.ndarray:
    """7-vector free-joint qpos of object ``name`` resting on ``support`` at (dx, dy)."""
    if name not in OBJECT_HALF_HEIGHT:
        raise ValueError(f"unknown object {name!r}; known: {list(ALL_OBJECTS)}")
    p = support_point(support, dx, dy)
    p[2] += OBJECT_HALF_HEIGHT[name] + 0.001
    fyaw = LAYOUT[SUPPORTS[support][0]][2]
    return np.concatenate([p, yaw_quat(yaw + fyaw)])


def add_distractors(
    spec: mujoco.MjSpec,
    rng: np.random.Generator,
    n: int,
    support: str = "table_a",
    occupied: Sequence[Sequence[float]] = (),
    clearance: float = 0.09,
    front_band: float = 0.35,
) -> list[str]:
    """Add ``n`` random primitive objects (free bodies ``distractor/<i>``) on ``support``.

    Shapes (box, sphere, cylinder, capsule), sizes (2-4 cm) and colours are random;
    positions avoid the world (x, y) points in ``occupied`` by ``clearance`` and stay
    within ``front_band`` of the support's front (-x) edge, where they are in view.
    Build-time: call before compiling. Returns the new body names.
    """
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    _, _, _, top, hx, hy = SUPPORTS[support]
    b = _Builder(spec)
    taken = [np.asarray(p[:2], float) for p in occupied]
    names = []
    kinds = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
    )
    start = sum(1 for body in spec.bodies if body.name.startswith("distractor/"))
    for i in range(start, start + n):
        for _ in range(200):
            dx = rng.uniform(-hx + 0.05, -hx + front_band)
            dy = rng.uniform(-hy + 0.05, hy - 0.05)
            p = support_point(support, dx, dy)
            if all(np.linalg.norm(p[:2] - q) > clearance for q in taken):
                break
        else:
            raise RuntimeError(f"no free spot left on {support!r} for distractor {i}")
        taken.append(p[:2])
        kind = kinds[int(rng.integers(len(kinds)))]
        s = rng.uniform(0.02, 0.04)
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            size, half_h = [s, rng.uniform(0.02, 0.04), rng.uniform(0.02, 0.04)], None
            half_h = size[2]
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            size, half_h = [s, 0, 0], s
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            size = [s, rng.uniform(0.02, 0.05), 0]
            half_h = size[1]
        else:  # capsule standing up
            size = [0.6 * s, rng.uniform(0.015, 0.04), 0]
            half_h = size[0] + size[1]
        hue = rng.uniform()
        rgba = (*colorsys.hsv_to_rgb(hue, rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0)), 1.0)
        name = f"distractor/{i}"
        mat = b.material(f"mat/{name}", rgba)
        body = _free_body(
            b, name, (p[0], p[1], top + half_h + 0.001), rng.uniform(-math.pi, math.pi)
        )
        body.add_geom(name=f"{name}/geom", type=kind, size=size, material=mat, density=500.0)
        names.append(name)
    return names


# --------------------------------------------------------------------------------------
# World building

_FIXTURE_BUILDERS = {
    "table_a": lambda b: _add_table(b, "table_a"),
    "table_b": lambda b: _add_table(b, "table_b"),
    "cart": _add_cart,
    "counter": _add_counter,
    "trash_bin": _add_trash_bin,
    "cabinet": _add_cabinet,
    "bin_white": lambda b: _add_sort_bin(b, "bin_white"),
    "bin_black": lambda b: _add_sort_bin(b, "bin_black"),
    "partition": _add_partition,
}


def build_world(
    config: SceneConfig | None = None,
    embodiment: Embodiment | None = None,
    robot_pos: Sequence[float] | None = None,
    robot_yaw: float = 0.0,
) -> mujoco.MjSpec:
    """Build the world spec: room, fixtures, objects, distractors, then the embodiment.

    The embodiment adds itself with ``embodiment.attach(spec, pos, yaw)`` (pos is
    (x, y, 0) on the floor); if it has ``register_graspables(spec, body_names)`` it is
    told every object and distractor it may grasp.
    """
    config = config or SceneConfig()
    config.validate()
    spec = mujoco.MjSpec()
    spec.modelname = "wamlab_kitchen"
    spec.compiler.degree = False  # joint ranges in radians (attached models keep their own units)
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.shadowsize = 0  # shadows and multisampling off: ~30x faster on CPU
    spec.visual.quality.offsamples = 0
    # Coarser primitive tessellation: boxes are not subdivided (numquads 1) and round
    # primitives use 16 x 8 facets; together ~3.5x faster at 64x64, no visible change.
    spec.visual.quality.numquads = 1
    spec.visual.quality.numslices = 16
    spec.visual.quality.numstacks = 8
    spec.visual.map.znear = 0.005
    spec.visual.headlight.ambient = [0.25, 0.25, 0.25]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]

    b = _Builder(spec)
    b.material("mat/legs", COLORS["legs"])
    _add_room(b, config)
    for name in ALL_FIXTURES:  # fixed order -> stable ids
        if name in config.fixtures:
            _FIXTURE_BUILDERS[name](b)
    _add_stand_regions(b, config.fixtures)
    if "table_a" in config.fixtures:
        mx, my = MARK_OFFSET
        p = support_point("table_a", mx, my)
        site = b.region(spec.worldbody, "mark", (p[0], p[1], p[2] + 0.03), (0.03, 0.03, 0.03))
        site.rgba = [0.9, 0.1, 0.1, 0.25]
        mark = b.material("mat/mark", COLORS["mark"])
        spec.worldbody.add_geom(
            name="mark",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[p[0], p[1], p[2] + 0.0005],
            size=[0.03, 0.03, 0.0005],
            material=mark,
            contype=0,
            conaffinity=0,
        )

    occupied = []
    for name in ALL_OBJECTS:
        if name not in config.objects:
            continue
        support, dx, dy, yaw = config.placement(name)
        q = object_rest_pose(name, support, dx, dy, yaw)
        body = spec.worldbody.add_body(name=name, pos=list(q[:3]), quat=list(q[3:]))
        body.add_freejoint(name=f"{name}/free")
        _build_object(b, name, body)
        if support == config.distractor_support:
            occupied.append(q[:2])
    if config.n_distractors:
        rng = np.random.default_rng(config.distractor_seed or 0)
        add_distractors(spec, rng, config.n_distractors, config.distractor_support, occupied)

    if embodiment is not None:
        pos = np.array([*(ROBOT_START if robot_pos is None else robot_pos[:2]), 0.0], float)
        embodiment.attach(spec, pos, float(robot_yaw))
        register = getattr(embodiment, "register_graspables", None)
        if register is not None:
            register(spec, graspable_names(spec))
    return spec


def graspable_names(spec: mujoco.MjSpec) -> list[str]:
    """Names of the scene's free-jointed objects and distractors in ``spec``."""
    names = [o for o in ALL_OBJECTS if spec.body(o) is not None]
    names += [body.name for body in spec.bodies if body.name.startswith("distractor/")]
    return names


def compile_world(
    config: SceneConfig | None = None,
    embodiment: Embodiment | None = None,
    robot_pos: Sequence[float] | None = None,
    robot_yaw: float = 0.0,
) -> tuple[mujoco.MjModel, mujoco.MjData, WorldHandles]:
    """Build and compile the world; bind and reset the embodiment; return handles.

    The cabinet door starts at ``config.door_angle``; objects start resting on their
    supports (call ``settle`` to let contacts relax).
    """
    config = config or SceneConfig()
    spec = build_world(config, embodiment, robot_pos, robot_yaw)
    model = spec.compile()
    data = mujoco.MjData(model)
    handles = _make_handles(model, config)
    pos = np.array([*(ROBOT_START if robot_pos is None else robot_pos[:2]), 0.0], float)
    handles.robot_pos, handles.robot_yaw = pos, float(robot_yaw)
    if handles.door_qpos >= 0:
        data.qpos[handles.door_qpos] = config.door_angle
    mujoco.mj_forward(model, data)
    if embodiment is not None:
        embodiment.bind(model, data)
        embodiment.reset(model, data, pos, float(robot_yaw))
        mujoco.mj_forward(model, data)
    return model, data, handles


def _make_handles(model: mujoco.MjModel, config: SceneConfig) -> WorldHandles:
    objects, qpos, dof, mats = {}, {}, {}, {}
    for i in range(model.nbody):
        name = model.body(i).name
        if name in OBJECT_HALF_HEIGHT or name.startswith("distractor/"):
            j = model.joint(f"{name}/free").id
            objects[name], qpos[name], dof[name] = (
                i,
                int(model.jnt_qposadr[j]),
                int(model.jnt_dofadr[j]),
            )
    for i in range(model.nmat):
        name = model.mat(i).name
        if name.startswith("mat/") and not name.startswith(("mat/floor/", "mat/wall/")):
            mats[name[4:]] = i
    fixtures = {f: model.body(f).id for f in ALL_FIXTURES if f in config.fixtures}
    if "cabinet" in fixtures:
        fixtures["cabinet/door"] = model.body("cabinet/door").id
    regions = {}
    for i in range(model.nsite):
        name = model.site(i).name
        if name.startswith("region/"):
            regions[name[len("region/") :]] = i
    lights = {
        model.light(i).name: i
        for i in range(model.nlight)
        if model.light(i).name.startswith("light/")
    }
    cameras = {
        model.cam(i).name: i for i in range(model.ncam) if model.cam(i).name.startswith("cam/")
    }
    door_joint = model.joint("cabinet/hinge").id if "cabinet" in fixtures else -1
    walls = [model.geom(f"wall/{s}").id for s in ("north", "south", "west", "east")]
    if "partition" in fixtures:
        walls += [model.geom("partition/left").id, model.geom("partition/right").id]
    h = WorldHandles(
        config=config,
        objects=objects,
        object_qpos=qpos,
        object_dof=dof,
        fixtures=fixtures,
        regions=regions,
        lights=lights,
        cameras=cameras,
        door_joint=door_joint,
        door_qpos=int(model.jnt_qposadr[door_joint]) if door_joint >= 0 else -1,
        floor_geom=model.geom("floor").id,
        wall_geoms=walls,
        floor_materials=[model.mat(f"mat/floor/{i}").id for i in range(len(FLOOR_STYLES))],
        wall_materials=[model.mat(f"mat/wall/{i}").id for i in range(len(WALL_STYLES))],
        object_materials=mats,
        distractors=[n for n in objects if n.startswith("distractor/")],
        defaults={},
        robot_pos=np.array([*ROBOT_START, 0.0]),
        robot_yaw=0.0,
    )
    h.defaults = _appearance(model)
    return h


# --------------------------------------------------------------------------------------
# Lookups, placement and success checks


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, what: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        n = {
            mujoco.mjtObj.mjOBJ_BODY: model.nbody,
            mujoco.mjtObj.mjOBJ_SITE: model.nsite,
            mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
        }[kind]
        known = [mujoco.mj_id2name(model, kind, k) for k in range(n)]
        if what == "region":
            known = sorted(k[len("region/") :] for k in known if k and k.startswith("region/"))
        else:
            known = sorted(k for k in known if k)
        raise KeyError(f"unknown {what} {name!r}; known: {known}")
    return i


def region_site_id(model: mujoco.MjModel, region: str) -> int:
    """Site id of a region, given as "sink" or "region/sink"."""
    full = region if region.startswith("region/") else f"region/{region}"
    return _id(model, mujoco.mjtObj.mjOBJ_SITE, full, "region")


def region_names(model: mujoco.MjModel) -> list[str]:
    """All region names in ``model`` (without the "region/" prefix)."""
    names = (model.site(i).name for i in range(model.nsite))
    return sorted(n[len("region/") :] for n in names if n.startswith("region/"))


def point_in_region(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    point: Sequence[float],
    region: str,
    margin: float = 0.0,
    ignore_z: bool = False,
) -> bool:
    """Whether world ``point`` lies inside the region's box (grown by ``margin``)."""
    sid = region_site_id(model, region)
    local = data.site_xmat[sid].reshape(3, 3).T @ (np.asarray(point, float) - data.site_xpos[sid])
    inside = np.abs(local) <= model.site_size[sid] + margin
    return bool(inside[:2].all() if ignore_z else inside.all())


def object_in_region(
    model: mujoco.MjModel, data: mujoco.MjData, body: str, region: str, margin: float = 0.0
) -> bool:
    """Whether the origin (geometric centre) of ``body`` lies inside ``region``.

    Regions are boxes: ``table_a`` is the 20 cm above the table top, ``sink`` the
    basin below the counter top, ``trash`` / ``bin_*`` / ``bowl`` / ``tote`` /
    ``storage_bin`` the container interiors, ``mark`` a 6 cm cube on table_a,
    ``stand_<fixture>`` floor areas (see ``STAND_POSES``).
    """
    bid = _id(model, mujoco.mjtObj.mjOBJ_BODY, body, "body")
    return point_in_region(model, data, data.xpos[bid], region, margin)


def door_angle(model: mujoco.MjModel, data: mujoco.MjData, joint: str = "cabinet/hinge") -> float:
    """Hinge angle of the cabinet door (rad): 0 closed, positive open."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint, "joint")
    return float(data.qpos[model.jnt_qposadr[jid]])


def door_closed(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    tol: float = DOOR_CLOSED_TOL,
    joint: str = "cabinet/hinge",
) -> bool:
    """Success check of Close Cabinet: the door angle is below ``tol`` (default 5 deg)."""
    return door_angle(model, data, joint) < tol


def set_door_angle(
    model: mujoco.MjModel, data: mujoco.MjData, angle: float, joint: str = "cabinet/hinge"
) -> None:
    """Set the door angle (rad) and zero its velocity."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint, "joint")
    data.qpos[model.jnt_qposadr[jid]] = angle
    data.qvel[model.jnt_dofadr[jid]] = 0.0


def object_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """World pose (x, y, z, qw, qx, qy, qz) of a free object from its joint."""
    jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}/free", "joint")
    a = model.jnt_qposadr[jid]
    return data.qpos[a : a + 7].copy()


def place_object(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    name: str,
    pos: Sequence[float],
    yaw: float = 0.0,
    quat: Sequence[float] | None = None,
) -> None:
    """Teleport free object ``name`` to ``pos`` with ``yaw`` (or ``quat``); zero its velocity."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}/free")
    if jid < 0:
        raise KeyError(f"unknown object {name!r} (no free joint {name}/free in the model)")
    a, v = model.jnt_qposadr[jid], model.jnt_dofadr[jid]
    data.qpos[a : a + 3] = pos
    data.qpos[a + 3 : a + 7] = yaw_quat(yaw) if quat is None else quat
    data.qvel[v : v + 6] = 0.0


def place_on_support(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    name: str,
    support: str,
    dx: float,
    dy: float,
    yaw: float = 0.0,
) -> None:
    """Put object ``name`` at rest on ``support`` at offset (dx, dy) from its centre."""
    q = object_rest_pose(name, support, dx, dy, yaw)
    place_object(model, data, name, q[:3], quat=q[3:])


def swap_objects(model: mujoco.MjModel, data: mujoco.MjData, a: str, b: str) -> None:
    """Exchange the (x, y) places of objects ``a`` and ``b`` (each keeps its height).

    Object-identity randomisation: the layout stays, which object is where changes.
    """
    pa, pb = object_pose(model, data, a), object_pose(model, data, b)
    za, zb = pa[2] - OBJECT_HALF_HEIGHT.get(a, 0.0), pb[2] - OBJECT_HALF_HEIGHT.get(b, 0.0)
    place_object(model, data, a, (pb[0], pb[1], zb + OBJECT_HALF_HEIGHT.get(a, 0.0)), quat=pa[3:])
    place_object(model, data, b, (pa[0], pa[1], za + OBJECT_HALF_HEIGHT.get(b, 0.0)), quat=pb[3:])


def settle(model: mujoco.MjModel, data: mujoco.MjData, seconds: float = 0.3) -> None:
    """Step physics for ``seconds`` so objects come to rest on their supports."""
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)


# --------------------------------------------------------------------------------------
# Sampling (pure functions of the generator)


def choose_target(rng: np.random.Generator, candidates: Sequence[str] = RISE_OBJECTS) -> str:
    """Pick which object is the task's target (object-identity randomisation)."""
    if not candidates:
        raise ValueError("choose_target needs at least one candidate")
    return str(candidates[int(rng.integers(len(candidates)))])


def sample_in_disc(rng: np.random.Generator, center: Sequence[float], radius: float) -> np.ndarray:
    """Uniform (x, y) in the disc of ``radius`` around ``center`` (area-uniform)."""
    r = radius * math.sqrt(rng.uniform())
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.asarray(center[:2], float) + r * np.array([math.cos(a), math.sin(a)])


def sample_in_annulus(
    rng: np.random.Generator, center: Sequence[float], r_min: float, r_max: float
) -> np.ndarray:
    """Uniform (x, y) with r_min <= distance to ``center`` <= r_max: out-of-range (OOD) places."""
    if not 0.0 <= r_min < r_max:
        raise ValueError(f"need 0 <= r_min < r_max, got r_min={r_min}, r_max={r_max}")
    r = math.sqrt(rng.uniform(r_min**2, r_max**2))
    a = rng.uniform(0.0, 2.0 * math.pi)
    return np.asarray(center[:2], float) + r * np.array([math.cos(a), math.sin(a)])


def sample_positions(
    rng: np.random.Generator,
    centers: dict[str, Sequence[float]],
    radius: float = 0.15,
    min_separation: float = 0.10,
    r_min: float = 0.0,
    max_tries: int = 200,
) -> dict[str, np.ndarray]:
    """Sample an (x, y) per name within ``radius`` of its centre, pairwise >= ``min_separation``.

    MIMO uses radius 0.15 (Box Stowing / Transport) and 0.20 (Object Sorting); with
    ``r_min > 0`` the samples come from the annulus instead (OOD positions).
    """
    out: dict[str, np.ndarray] = {}
    for name, c in centers.items():
        for _ in range(max_tries):
            p = (
                sample_in_annulus(rng, c, r_min, radius)
                if r_min > 0
                else sample_in_disc(rng, c, radius)
            )
            if all(np.linalg.norm(p - q) >= min_separation for q in out.values()):
                out[name] = p
                break
        else:
            raise RuntimeError(
                f"could not place {name!r} {min_separation} m from the others in {max_tries} tries"
            )
    return out


def sample_robot_start(
    rng: np.random.Generator,
    center: Sequence[float] = ROBOT_START,
    yaw: float = 0.0,
    radius: float = 0.30,
    yaw_range: float = math.radians(10.0),
) -> tuple[np.ndarray, float]:
    """Start (x, y) within ``radius`` (MIMO: 0.30 m) and yaw within +-``yaw_range``."""
    return sample_in_disc(rng, center, radius), float(yaw + rng.uniform(-yaw_range, yaw_range))


def sample_on_support(
    rng: np.random.Generator,
    support: str,
    center: tuple[float, float] = (0.0, 0.0),
    radius: float = 0.15,
    r_min: float = 0.0,
    margin: float = 0.06,
) -> tuple[float, float]:
    """(dx, dy) offset on ``support`` near ``center`` (support-relative), kept ``margin`` inside the edges."""
    if support not in SUPPORTS:
        raise ValueError(f"unknown support {support!r}; known: {sorted(SUPPORTS)}")
    hx, hy = SUPPORTS[support][4:]
    for _ in range(200):
        p = (
            sample_in_annulus(rng, center, r_min, radius)
            if r_min > 0
            else sample_in_disc(rng, center, radius)
        )
        if abs(p[0]) <= hx - margin and abs(p[1]) <= hy - margin:
            return float(p[0]), float(p[1])
    raise RuntimeError(f"no point within {radius} m of {center} fits on {support!r}")


# --------------------------------------------------------------------------------------
# Appearance randomisation (run time, on the compiled model)


def _appearance(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    return {
        "mat_rgba": model.mat_rgba.copy(),
        "geom_matid": model.geom_matid.copy(),
        "light_pos": model.light_pos.copy(),
        "light_dir": model.light_dir.copy(),
        "light_diffuse": model.light_diffuse.copy(),
        "light_ambient": model.light_ambient.copy(),
        "light_specular": model.light_specular.copy(),
        "headlight": np.concatenate([model.vis.headlight.ambient, model.vis.headlight.diffuse]),
    }


def restore_appearance(model: mujoco.MjModel, handles: WorldHandles) -> None:
    """Undo every randomize_* call: colours, background and lights as compiled."""
    d = handles.defaults
    model.mat_rgba[:] = d["mat_rgba"]
    model.geom_matid[:] = d["geom_matid"]
    for k in ("light_pos", "light_dir", "light_diffuse", "light_ambient", "light_specular"):
        getattr(model, k)[:] = d[k]
    model.vis.headlight.ambient[:] = d["headlight"][:3]
    model.vis.headlight.diffuse[:] = d["headlight"][3:]


def _jitter_rgb(
    rng: np.random.Generator, rgb: np.ndarray, hue: float, sat: float, val: float
) -> np.ndarray:
    h, s, v = colorsys.rgb_to_hsv(*np.clip(rgb, 0, 1))
    h = (h + rng.uniform(-hue, hue)) % 1.0
    s = float(np.clip(s + rng.uniform(-sat, sat), 0, 1))
    v = float(np.clip(v + rng.uniform(-val, val), 0, 1))
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def randomize_colors(
    model: mujoco.MjModel,
    handles: WorldHandles,
    rng: np.random.Generator,
    strength: float = 1.0,
    objects: bool = True,
    fixtures: bool = True,
) -> None:
    """Re-colour fixtures and objects (from their compiled colours, not cumulative).

    Fixtures get any hue at ``strength`` 1; ordinary objects a hue shift of up to
    0.15 * strength; colour-coded objects and bins (``SEMANTIC_COLORS``) keep their
    class (white stays white, black stays black) with a small brightness jitter.
    """
    base = handles.defaults["mat_rgba"]
    for key, mid in handles.object_materials.items():
        is_object = key in OBJECT_HALF_HEIGHT or key.startswith("distractor/")
        if (is_object and not objects) or (not is_object and not fixtures):
            continue
        rgb = base[mid, :3]
        if key in SEMANTIC_COLORS:
            new = np.clip(rgb + rng.uniform(-0.06, 0.06) * strength, 0, 1)
        elif is_object:
            new = _jitter_rgb(rng, rgb, 0.15 * strength, 0.2 * strength, 0.15 * strength)
        else:
            new = _jitter_rgb(rng, rgb, 0.5 * strength, 0.4 * strength, 0.25 * strength)
        model.mat_rgba[mid, :3] = new


def randomize_background(
    model: mujoco.MjModel, handles: WorldHandles, rng: np.random.Generator, strength: float = 1.0
) -> None:
    """Switch floor and wall textures among the compiled styles and tint them (FLOMO/LaST background OOD)."""
    fm = handles.floor_materials[int(rng.integers(len(handles.floor_materials)))]
    wm = handles.wall_materials[int(rng.integers(len(handles.wall_materials)))]
    model.geom_matid[handles.floor_geom] = fm
    for g in handles.wall_geoms:
        model.geom_matid[g] = wm
    base = handles.defaults["mat_rgba"]
    for mid in (*handles.floor_materials, *handles.wall_materials):
        tint = 1.0 - strength * rng.uniform(0.0, 0.4, size=3)
        model.mat_rgba[mid, :3] = np.clip(base[mid, :3] * tint, 0, 1)


def randomize_lighting(
    model: mujoco.MjModel, handles: WorldHandles, rng: np.random.Generator, strength: float = 1.0
) -> None:
    """Random intensity (x0.5..1.4), colour temperature, light positions and directions."""
    d = handles.defaults
    for lid in handles.lights.values():
        gain = math.exp(strength * rng.uniform(math.log(0.5), math.log(1.4)))
        tint = 1.0 + strength * rng.uniform(-0.15, 0.15, size=3)
        model.light_diffuse[lid] = np.clip(d["light_diffuse"][lid] * gain * tint, 0, 1)
        model.light_ambient[lid] = np.clip(d["light_ambient"][lid] * gain, 0, 1)
        model.light_pos[lid] = d["light_pos"][lid] + strength * rng.normal(0, [0.5, 0.5, 0.1])
        dirv = d["light_dir"][lid] + strength * rng.normal(0, 0.25, size=3)
        dirv[2] = -abs(dirv[2]) - 0.2  # keep pointing down
        model.light_dir[lid] = dirv / np.linalg.norm(dirv)
    amb = d["headlight"][:3] * math.exp(strength * rng.uniform(math.log(0.5), math.log(1.5)))
    model.vis.headlight.ambient[:] = np.clip(amb, 0, 1)
